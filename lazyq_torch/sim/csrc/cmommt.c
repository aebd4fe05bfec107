/* The CMOMMT simulator's sensing and motion (called by lazyq_torch.sim.kernels), op for op the
   float32 operations of its torch version (lazyq_torch.sim.sensing, lazyq_torch.sim.motion). */
#include "lazyq_simd.h"

/* ------------------------------------------------------------------ CMOMMT sensing
   The sensing rings of lazyq_torch.sim.sensing.sense, op for op in float32: offsets by
   subtraction, distance sqrt(fma(dy, dy, dx * dx)) (torch's vector_norm over a last axis of 2),
   bearing atan2f (torch's scalar atan2 on strided views is the C library's), Python-style
   remainder (exact fmod), sector floor(bearing * (S / 2 pi)) clamped, proximity 1 - d / range,
   max per sector. tests/test_fast_paths.py checks it against torch bit for bit. */
/* py_remainder: lazyq_simd.h. */

static inline int64_t sector_of(float bearing_world, float heading, int64_t S, float two_pi, float scale) {
    float bearing = py_remainder(bearing_world - heading, two_pi);
    int64_t sector = (int64_t)floorf(bearing * scale);
    return sector < 0 ? 0 : (sector > S - 1 ? S - 1 : sector);
}

/* atan2(y, x) within 1.3e-5 (Abramowitz & Stegun 4.4.49 on [0, 1], float evaluation), for
   max(|x|, |y|) >= 1e-30. */
static inline float atan2_near(float y, float x) {
    float ax = fabsf(x), ay = fabsf(y);
    float z = (ax < ay ? ax : ay) / (ax < ay ? ay : ax), s = z * z;
    float p = ((((0.0208351f * s - 0.0851330f) * s + 0.1801410f) * s - 0.3302995f) * s + 0.9998660f) * z;
    if (ay > ax) p = 1.57079633f - p;
    if (x < 0.0f) p = 3.14159265f - p;
    return y < 0.0f ? -p : p;
}

/* The sector of floor(((atan2f(dy, dx) - heading) mod 2 pi) * scale), clamped, exactly: from an
   approximate angle when both ends of its error interval give the same sector (the map from
   the angle to the sector is monotone between wraps), else from atan2f itself. */
static inline int64_t bearing_sector(float dx, float dy, float heading, int64_t S, float two_pi, float scale) {
    const float margin = 1e-4f;  /* > 7x the approximation's error plus atan2f's */
    if (fabsf(dx) + fabsf(dy) >= 1e-30f) {
        float near = atan2_near(dy, dx);
        int64_t lo = sector_of(near - margin, heading, S, two_pi, scale);
        if (lo == sector_of(near + margin, heading, S, two_pi, scale)) return lo;
    }
    return sector_of(atan2f(dy, dx), heading, S, two_pi, scale);
}

static inline void ring_put(float* ring, float dx, float dy, float d, float heading, float range, int64_t S,
                            float two_pi, float scale) {
    int64_t sector = bearing_sector(dx, dy, heading, S, two_pi, scale);
    float proximity = 1.0f - d / range;
    if (proximity > ring[sector]) ring[sector] = proximity;
}

#if defined(LQ_SIMD_AVX2) && defined(__FMA__)
/* The sensing of 8 points at once (lane masks: bits 0..7), with AVX2 and FMA. */
#define SENSE_LANES 8
static inline __m256 abs8(__m256 a) { return _mm256_andnot_ps(_mm256_set1_ps(-0.0f), a); }
static inline unsigned mask8(__m256 m) { return (unsigned)_mm256_movemask_ps(m); }

/* sector_of for 8 angles; lanes whose remainder would need fmodf are added to *slow. */
static inline __m256i sector_lanes(__m256 angle, __m256 heading, int64_t S, float two_pi, float scale, unsigned* slow) {
    const __m256 b = _mm256_set1_ps(two_pi), sign = _mm256_set1_ps(-0.0f), zero = _mm256_setzero_ps();
    __m256 a = _mm256_sub_ps(angle, heading);
    __m256 aa = abs8(a);
    *slow |= mask8(_mm256_cmp_ps(aa, _mm256_set1_ps(2.0f * two_pi), _CMP_GE_OQ));
    __m256 wide = _mm256_cmp_ps(aa, b, _CMP_GE_OQ);
    __m256 m = _mm256_blendv_ps(a, _mm256_sub_ps(a, _mm256_or_ps(_mm256_and_ps(a, sign), b)), wide);  /* a - copysign(b, a) */
    m = _mm256_blendv_ps(m, _mm256_add_ps(m, b), _mm256_cmp_ps(m, zero, _CMP_LT_OQ));
    __m256i sector = _mm256_cvttps_epi32(_mm256_floor_ps(_mm256_mul_ps(m, _mm256_set1_ps(scale))));
    sector = _mm256_max_epi32(sector, _mm256_setzero_si256());
    return _mm256_min_epi32(sector, _mm256_set1_epi32((int)(S - 1)));
}

/* The sectors of the lanes in of bearings (dx, dy) from a robot of heading h: exactly
   bearing_sector's, from the approximate angle of 8 lanes at once, with atan2f for the lanes
   within its error of an edge. */
static inline void sectors_of_lanes(__m256 vx, __m256 vy, unsigned in, float heading, int64_t S, float two_pi,
                                    float scale, int32_t* out) {
    const __m256 sign = _mm256_set1_ps(-0.0f), margin = _mm256_set1_ps(1e-4f), zero = _mm256_setzero_ps();
    __m256 ax = abs8(vx), ay = abs8(vy);
    __m256 tiny = _mm256_cmp_ps(_mm256_add_ps(ax, ay), _mm256_set1_ps(1e-30f), _CMP_LT_OQ);
    unsigned slow = mask8(tiny) & in;
    __m256 z = _mm256_div_ps(_mm256_min_ps(ax, ay), _mm256_blendv_ps(_mm256_max_ps(ax, ay), _mm256_set1_ps(1.0f), tiny));
    __m256 s = _mm256_mul_ps(z, z);
    __m256 p = _mm256_sub_ps(_mm256_mul_ps(_mm256_set1_ps(0.0208351f), s), _mm256_set1_ps(0.0851330f));
    p = _mm256_add_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(0.1801410f));
    p = _mm256_sub_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(0.3302995f));
    p = _mm256_add_ps(_mm256_mul_ps(p, s), _mm256_set1_ps(0.9998660f));
    p = _mm256_mul_ps(p, z);
    p = _mm256_blendv_ps(p, _mm256_sub_ps(_mm256_set1_ps(1.57079633f), p), _mm256_cmp_ps(ay, ax, _CMP_GT_OQ));
    p = _mm256_blendv_ps(p, _mm256_sub_ps(_mm256_set1_ps(3.14159265f), p), _mm256_cmp_ps(vx, zero, _CMP_LT_OQ));
    p = _mm256_xor_ps(p, _mm256_and_ps(_mm256_cmp_ps(vy, zero, _CMP_LT_OQ), sign));
    __m256 vh = _mm256_set1_ps(heading);
    __m256i lo = sector_lanes(_mm256_sub_ps(p, margin), vh, S, two_pi, scale, &slow);
    __m256i hi = sector_lanes(_mm256_add_ps(p, margin), vh, S, two_pi, scale, &slow);
    slow |= ~mask8(_mm256_castsi256_ps(_mm256_cmpeq_epi32(lo, hi))) & 0xFFu;
    _mm256_storeu_si256((__m256i*)out, lo);
    slow &= in;
    if (slow) {
        float dx[SENSE_LANES], dy[SENSE_LANES];
        _mm256_storeu_ps(dx, vx); _mm256_storeu_ps(dy, vy);
        while (slow) {
            int l = __builtin_ctz(slow);
            slow &= slow - 1;
            out[l] = (int32_t)sector_of(atan2f(dy[l], dx[l]), heading, S, two_pi, scale);
        }
    }
}

/* Each lane l of in: ring[sector[l]] = max(ring[sector[l]], 1 - d[l] / range); marks seen. */
static inline void ring_lanes(float* ring, __m256 vx, __m256 vy, __m256 vd, unsigned in, float heading, float range,
                              int64_t S, float two_pi, float scale, uint8_t* seen) {
    int32_t sector[SENSE_LANES];
    float proximity[SENSE_LANES];
    sectors_of_lanes(vx, vy, in, heading, S, two_pi, scale, sector);
    _mm256_storeu_ps(proximity, _mm256_sub_ps(_mm256_set1_ps(1.0f), _mm256_div_ps(vd, _mm256_set1_ps(range))));
    while (in) {
        int l = __builtin_ctz(in);
        in &= in - 1;
        if (seen) seen[l] = 1;
        if (proximity[l] > ring[sector[l]]) ring[sector[l]] = proximity[l];
    }
}

/* Offsets (dx, dy) and distances of the n points (px, py) from (x, y); the lanes within range. */
static inline unsigned sensed_lanes(const float* px, const float* py, int64_t n, float x, float y, float range,
                                    __m256* vx, __m256* vy, __m256* vd) {
    unsigned valid = n >= SENSE_LANES ? 0xFFu : (1u << n) - 1u;
    __m256i load = lanes_of_bits(valid);
    *vx = _mm256_sub_ps(_mm256_maskload_ps(px, load), _mm256_set1_ps(x));
    *vy = _mm256_sub_ps(_mm256_maskload_ps(py, load), _mm256_set1_ps(y));
    *vd = _mm256_sqrt_ps(_mm256_fmadd_ps(*vy, *vy, _mm256_mul_ps(*vx, *vx)));
    return mask8(_mm256_cmp_ps(*vd, _mm256_set1_ps(range), _CMP_LE_OQ)) & valid;
}
#endif

/* The sensing path compiled: the vector one of lazyq_simd.h where it has one here, else the
   scalar loops (the portable vector extensions have no fma / sqrt / atan2). */
#if defined(LQ_SIMD_AVX2) && defined(__FMA__)
#define SENSE_VECTOR 1
#define SENSE_PATH "avx2"
#else
#define SENSE_PATH "scalar"
#endif

/* The SIMD path of the sensing: "avx2" or "scalar" (see above). */
const char* lq_simd_path(void) { return SENSE_PATH; }

/* Environments [e0, e1): situations (E, R, 2S) and observed (E, M) must be zero on entry. With
   count (E,) given, also the observed targets per environment, and with reward (E,) the team
   reward sign(count - previous). Returns 0, or -1 without memory. */
int64_t lq_sense(int64_t e0, int64_t e1, int64_t R, int64_t M, int64_t S, const float* robot_pos,
                 const float* robot_heading, const float* target_pos, const float* sensor_range, float two_pi,
                 float scale, float* situations, uint8_t* observed, const int64_t* previous, int64_t* count,
                 int64_t* reward) {
#if defined(SENSE_VECTOR)
    float* xs = (float*)malloc(sizeof(float) * 2 * (M + R + 1));
    if (!xs) return -1;
    float *txs = xs, *tys = xs + M, *rxs = xs + 2 * M, *rys = xs + 2 * M + R;
#endif
    for (int64_t e = e0; e < e1; e++) {
        const float* rp = robot_pos + e * R * 2;
        const float* tp = target_pos + e * M * 2;
        uint8_t* seen = observed + e * M;
#if defined(SENSE_VECTOR)
        for (int64_t m = 0; m < M; m++) { txs[m] = tp[2 * m]; tys[m] = tp[2 * m + 1]; }
        for (int64_t o = 0; o < R; o++) { rxs[o] = rp[2 * o]; rys[o] = rp[2 * o + 1]; }
#endif
        for (int64_t r = 0; r < R; r++) {
            float x = rp[2 * r], y = rp[2 * r + 1], heading = robot_heading[e * R + r], range = sensor_range[r];
            float* ring = situations + (e * R + r) * 2 * S;
#if defined(SENSE_VECTOR)
            __m256 vx, vy, vd;
            for (int64_t m0 = 0; m0 < M; m0 += SENSE_LANES) {
                unsigned in = sensed_lanes(txs + m0, tys + m0, M - m0, x, y, range, &vx, &vy, &vd);
                if (in) ring_lanes(ring, vx, vy, vd, in, heading, range, S, two_pi, scale, seen + m0);
            }
            for (int64_t o0 = 0; o0 < R; o0 += SENSE_LANES) {
                unsigned in = sensed_lanes(rxs + o0, rys + o0, R - o0, x, y, range, &vx, &vy, &vd);
                if (r >= o0 && r < o0 + SENSE_LANES) in &= ~(1u << (r - o0));
                if (in) ring_lanes(ring + S, vx, vy, vd, in, heading, range, S, two_pi, scale, NULL);
            }
#else
            for (int64_t m = 0; m < M; m++) {
                float dx = tp[2 * m] - x, dy = tp[2 * m + 1] - y;
                float d = sqrtf(fmaf(dy, dy, dx * dx));
                if (!(d <= range)) continue;
                seen[m] = 1;
                ring_put(ring, dx, dy, d, heading, range, S, two_pi, scale);
            }
            for (int64_t o = 0; o < R; o++) {
                if (o == r) continue;
                float dx = rp[2 * o] - x, dy = rp[2 * o + 1] - y;
                float d = sqrtf(fmaf(dy, dy, dx * dx));
                if (!(d <= range)) continue;
                ring_put(ring + S, dx, dy, d, heading, range, S, two_pi, scale);
            }
#endif
        }
        if (count) {
            int64_t c = 0;
            for (int64_t m = 0; m < M; m++) c += seen[m];
            count[e] = c;
            if (reward) reward[e] = (c > previous[e]) - (c < previous[e]);
        }
    }
#if defined(SENSE_VECTOR)
    free(xs);
#endif
    return 0;
}

/* ------------------------------------------------------------------ CMOMMT motion
   lazyq_torch.sim.CMOMMT.step's torch ops (lazyq_torch.sim.motion), op for op in float32 (no fused multiply-add: the
   library is built with -ffp-contract=off), except the cos / sin of the headings, which torch
   computes between the two calls (its vectorised cos / sin are not the C library's):
   lq_step_headings before them, lq_step_positions after. Python scalars enter torch's ops as
   float32, so they come here as float32 too. */
static inline float clampf(float x, float lo, float hi) { return x < lo ? lo : (x > hi ? hi : x); }
static inline float wrapf(float a, float pi, float two_pi) { return py_remainder(a + pi, two_pi) - pi; }
static inline float norm2(float x, float y) { return sqrtf(fmaf(y, y, x * x)); }

/* counter_uniform(seed, stream, episode, t, env, target, 0) of lazyq_torch.hashing, from the state
   after the scalar prefix (seed, stream, episode, t). */
static inline float target_uniform(uint32_t prefix, int64_t env, int64_t target) {
    uint32_t h = mix32(mix32(mix32(prefix ^ (uint32_t)env) ^ (uint32_t)target) ^ 0u);
    return (float)(h >> 8) * (1.0f / 16777216.0f);
}

/* Robots: rotation and forward speed from the actions, new headings. Targets (move_targets):
   turn with probability p_turn to a uniform heading, the two uniforms of environment
   env0 + e and target m drawn from the prefixes turn_prefix and heading_prefix. */
int64_t lq_step_headings(int64_t E, int64_t R, int64_t M, const float* actions, const float* robot_heading,
                         const float* max_speed, float* robot_heading_out, float* forward_out,
                         int64_t move_targets, uint32_t turn_prefix, uint32_t heading_prefix, int64_t env0,
                         float p_turn, const float* target_heading, float* target_heading_out, float pi,
                         float two_pi) {
    for (int64_t e = 0; e < E; e++)
        for (int64_t r = 0; r < R; r++) {
            int64_t i = e * R + r;
            float rotation = clampf(actions[2 * i], -1.0f, 1.0f) * pi;
            forward_out[i] = clampf(actions[2 * i + 1], 0.0f, 1.0f) * max_speed[r];
            robot_heading_out[i] = wrapf(robot_heading[i] + rotation, pi, two_pi);
        }
    if (move_targets)
        for (int64_t e = 0; e < E; e++)
            for (int64_t m = 0; m < M; m++) {
                int64_t i = e * M + m;
                target_heading_out[i] = target_uniform(turn_prefix, env0 + e, m) < p_turn
                    ? wrapf(two_pi * target_uniform(heading_prefix, env0 + e, m), pi, two_pi) : target_heading[i];
            }
    return 0;
}

/* Scale a position back onto the disk when outside (lazyq_torch.sim.motion.project_inside). */
static inline void project_inside(float* x, float* y, float radius) {
    float norm = norm2(*x, *y);
    float scale = norm > radius ? radius / (norm > 1e-12f ? norm : 1e-12f) : 1.0f;
    *x = *x * scale; *y = *y * scale;
}

/* Environments [e0, e1): robots move (cos / sin of their new headings given), targets move and
   bounce (cos / sin of their headings given; move_targets = 0 for static targets). Writes new
   positions and target headings. */
int64_t lq_step_positions(int64_t e0, int64_t e1, int64_t R, int64_t M, const float* robot_pos,
                          const float* robot_cos, const float* robot_sin, const float* forward, float* robot_pos_out,
                          int64_t move_targets, const float* target_pos, const float* target_heading,
                          const float* target_cos, const float* target_sin, const float* target_speed,
                          float* target_pos_out, float* target_heading_out, const float* arena_radius) {
    for (int64_t e = e0; e < e1; e++) {
        float radius = arena_radius[e];
        for (int64_t r = 0; r < R; r++) {
            int64_t i = e * R + r;
            float x = robot_pos[2 * i] + forward[i] * robot_cos[i];
            float y = robot_pos[2 * i + 1] + forward[i] * robot_sin[i];
            project_inside(&x, &y, radius);
            robot_pos_out[2 * i] = x; robot_pos_out[2 * i + 1] = y;
        }
        if (!move_targets) continue;
        for (int64_t m = 0; m < M; m++) {
            int64_t i = e * M + m;
            float ux = target_cos[i], uy = target_sin[i];
            float x = target_pos[2 * i] + target_speed[i] * ux;
            float y = target_pos[2 * i + 1] + target_speed[i] * uy;
            float heading = target_heading[i];
            float norm = norm2(x, y);
            if (norm > radius) {
                float safe = norm > 1e-12f ? norm : 1e-12f;
                float nx = x / safe, ny = y / safe;
                float overshoot = 2.0f * (norm - radius);
                float rx = x - overshoot * nx, ry = y - overshoot * ny;
                float along = 2.0f * (ux * nx + uy * ny);
                float mx = ux - along * nx, my = uy - along * ny;
                x = rx; y = ry;
                heading = atan2f(my, mx);
            }
            project_inside(&x, &y, radius);
            target_pos_out[2 * i] = x; target_pos_out[2 * i + 1] = y;
            target_heading_out[i] = heading;
        }
    }
    return 0;
}
