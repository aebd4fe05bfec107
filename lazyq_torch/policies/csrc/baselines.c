/* The hand-written baselines' decisions (lazyq_torch.policies.CenterOfGravityPolicy and
   ACMOMMTPolicy), op for op the float32 operations of their torch versions, which stay the
   reference (tests/test_baselines_fast.py checks the two bit for bit).

   What makes the results the same bit for bit:
   * offsets by subtraction, distances sqrtf(fmaf(dy, dy, dx * dx)) (torch's vector_norm over a
     last axis of 2, as in sim/csrc/cmommt.c), divisions as divisions, Python floats as the
     float32 values torch's ops use (passed in), no other fused multiply-add (built with
     -ffp-contract=off);
   * sums over the targets or the robots in the order of torch's CPU sum over a non-last axis
     (torch_sum below): where a sum's nonzero terms stand changes its rounding;
   * atan2f, the C library's (torch's atan2 on the strided (..., 2) views of heading_action is
     its scalar loop, which calls it), and Python's remainder as torch computes it (exact).
   * the wandering RandomPolicy's draws from the counter-based hash (lazyq_torch.hashing), exact.
   Only the box test that skips what a robot cannot sense runs on lazyq_simd.h's vectors (exact
   subtractions and comparisons on every SIMD path); the rest is scalar, the same on every build
   (tests/test_baselines_fast.py builds native, x86-64 and scalar). Per robot the work is
   proportional to what it senses, so no (E, R, R, M) "is another robot nearer" array exists. */
#include "lazyq_simd.h"

static inline float clampf(float x, float lo, float hi) { return x < lo ? lo : (x > hi ? hi : x); }
static inline float norm2(float x, float y) { return sqrtf(fmaf(y, y, x * x)); }

/* ceil(log2(x)), 1 for x <= 2: ATen's CeilLog2 (native/cpu/utils.h). */
static inline int64_t ceil_log2(int64_t x) {
    if (x <= 2) return 1;
    int64_t bits = 0;
    for (uint64_t v = (uint64_t)(x - 1); v; v >>= 1) bits++;
    return bits;
}

/* The sum of n terms x[0 .. n) that are zero but for count of them, x[index[c]] = value[c]
   (index ascending), in the order of torch's CPU sum over a reduced axis that is not the last
   one (ATen native/cpu/SumKernel.cpp, scalar_outer_sum -> row_sum): x read as an (n / 4, 4)
   array, four partial sums over its rows, each a cascade (multi_row_sum: chunks of
   2^level_power rows summed in order, the chunk sums carried up 4 levels), the n % 4 last terms
   added to the first partial sum, then the other three added to it; the output starts at 0.
   Every accumulator starts at +0, so none is ever -0 (x + y is -0 only when both are): a zero
   term, +0 or -0, leaves it as it is, and so does the carry of a zero. The zero terms (what a
   robot does not sense: a zero magnitude times a unit vector) are left out; where the others
   stand does matter, so each keeps its index, and the carries happen at the same chunk ends. */
static float torch_sum(const int64_t* index, const float* value, int64_t count, int64_t n) {
    const int64_t rows = n / 4;
    const int64_t level_power = ceil_log2(rows) / 4 > 4 ? ceil_log2(rows) / 4 : 4;
    const int64_t level_step = (int64_t)1 << level_power, level_mask = level_step - 1;
    float acc[4][4] = {{0.0f}};
    int64_t i = 0, c = 0;
    while (i + level_step <= rows) {
        i += level_step;
        for (; c < count && index[c] < 4 * i; c++) acc[0][index[c] & 3] += value[c];
        for (int j = 1; j < 4; j++) {
            for (int k = 0; k < 4; k++) {
                acc[j][k] += acc[j - 1][k];
                acc[j - 1][k] = 0.0f;
            }
            if (i & (level_mask << (j * level_power))) break;
        }
    }
    for (; c < count && index[c] < 4 * rows; c++) acc[0][index[c] & 3] += value[c];
    for (int j = 1; j < 4; j++)
        for (int k = 0; k < 4; k++) acc[0][k] += acc[j][k];
    float sum = acc[0][0];
    for (; c < count; c++) sum += value[c];
    for (int k = 1; k < 4; k++) sum += acc[0][k];
    return 0.0f + sum;
}

/* policies/base.py heading_action: turn towards the world-frame direction (dx, dy), move
   forward (fractions of the max speed), both clipped. */
static inline void heading_action(float dx, float dy, float heading, float forward, float pi, float two_pi,
                                  float* action) {
    float turn = py_remainder(atan2f(dy, dx) - heading + pi, two_pi) - pi;
    action[0] = clampf(turn / pi, -1.0f, 1.0f);
    action[1] = clampf(forward, 0.0f, 1.0f);
}

/* The wandering RandomPolicy (policies/random.py) of robot r: sim.agent_uniform(stream, 3),
   the hash of (seed, stream, episode, t, env, r, draw), here continued from env_state, the
   state after (seed, stream, episode, t, env); a fresh action (2 u0 - 1, u1) when restarting
   (held NULL) or when u2 < p_change, else the held one. Written to out (2). */
static inline void wander_action(uint32_t env_state, int64_t r, float p_change, const float* held, float* out) {
    const float unit = 1.0f / 16777216.0f;
    uint32_t h = mix32(env_state ^ (uint32_t)r);
    if (!held || (float)(mix32(h ^ 2u) >> 8) * unit < p_change) {
        out[0] = 2.0f * ((float)(mix32(h ^ 0u) >> 8) * unit) - 1.0f;
        out[1] = (float)(mix32(h ^ 1u) >> 8) * unit;
    } else {
        out[0] = held[0];
        out[1] = held[1];
    }
}

/* The points (xs[m], ys[m]), m < n (arrays padded to a multiple of LANES), that robot (x, y)
   of range senses, ascending, but skip, into index, with their offsets (ox, oy) and distances
   (dist, if given): offsets by subtraction, distance sqrtf(fmaf(dy, dy, dx * dx)) (torch's
   vector_norm over a last axis of 2), sensed when <= range. The distance is at least each
   |offset component| (sqrtf of the rounded square of one is itself, unless the square
   underflows: below 1.1e-19 every point is tested), so a point outside the box of the range is
   not sensed: the box test runs on LANES points at once (lazyq_simd.h), the distance only for
   the points inside. Returns their number. */
static inline int64_t sensed_points(const float* xs, const float* ys, int64_t n, int64_t skip, float x, float y,
                                    float range, int64_t* index, float* ox, float* oy, float* dist) {
    int64_t count = 0;
    const vec vx = VSET1(x), vy = VSET1(y);
    const float box_range = range >= 1.1e-19f ? range : INFINITY;
    for (int64_t base = 0; base < n; base += LANES) {
        lanemask valid = valid_lanes(base, n);
        lanemask box = VLESS_EQ(valid, VABSDIFF(VLOAD(xs + base), vx), box_range) &
                       VLESS_EQ(valid, VABSDIFF(VLOAD(ys + base), vy), box_range);
        for (; box; box &= box - 1) {
            int64_t m = base + __builtin_ctz((unsigned)box);
            float dx = xs[m] - x, dy = ys[m] - y, d = norm2(dx, dy);
            if (!(d <= range) || m == skip) continue;
            index[count] = m;
            ox[count] = dx;
            oy[count] = dy;
            if (dist) dist[count] = d;
            count++;
        }
    }
    return count;
}

/* (xs, ys), each padded with zeros to a multiple of LANES, of the n points (x, y) at p. */
static inline void split_points(const float* p, int64_t n, float* xs, float* ys) {
    int64_t filled = (n + LANES - 1) / LANES * LANES;
    for (int64_t m = 0; m < filled; m++) {
        xs[m] = m < n ? p[2 * m] : 0.0f;
        ys[m] = m < n ? p[2 * m + 1] : 0.0f;
    }
}

/* Floats to allocate for n points padded by split_points (at least LANES). */
static inline int64_t padded(int64_t n) { return (n + LANES - 1) / LANES * LANES + LANES; }

/* CenterOfGravityPolicy.act for environments [e0, e1) (environment e is env0 + e of the
   simulator's random streams): robot r turns to the centroid of the targets it senses and moves
   at most the distance to it (forward = distance / max speed), or at full speed (forward = 1)
   when full_speed is nonzero; one that senses none takes its
   wander action. The wander actions of every robot (E, R, 2) are written to wander (held (E, R, 2)
   the previous ones, NULL on a restart: wander_action), the actions (E, R, 2) to actions.
   Returns 0, or -1 without memory. */
int64_t lq_center_of_gravity(int64_t e0, int64_t e1, int64_t R, int64_t M, const float* robot_pos,
                             const float* robot_heading, const float* target_pos, const float* sensor_range,
                             const float* max_speed, uint32_t wander_prefix, int64_t env0, float p_change,
                             const float* held, float* wander, float pi, float two_pi, float* actions,
                             int64_t full_speed) {
    int64_t m_max = padded(M);
    float* work = (float*)malloc(sizeof(float) * 4 * m_max);
    int64_t* index = (int64_t*)malloc(sizeof(int64_t) * m_max);
    if (!work || !index) { free(work); free(index); return -1; }
    float *sx = work, *sy = work + m_max, *txs = sy + m_max, *tys = txs + m_max;
    for (int64_t e = e0; e < e1; e++) {
        const float* rp = robot_pos + e * R * 2;
        uint32_t env_state = mix32(wander_prefix ^ (uint32_t)(env0 + e));
        split_points(target_pos + e * M * 2, M, txs, tys);
        for (int64_t r = 0; r < R; r++) {
            int64_t i = e * R + r;
            wander_action(env_state, r, p_change, held ? held + 2 * i : NULL, wander + 2 * i);
            /* the nonzero terms of offsets * sensed (the others: see torch_sum) */
            int64_t n_sensed = sensed_points(txs, tys, M, -1, rp[2 * r], rp[2 * r + 1], sensor_range[r], index, sx, sy,
                                             NULL);
            if (n_sensed == 0) {
                actions[2 * i] = wander[2 * i];
                actions[2 * i + 1] = wander[2 * i + 1];
                continue;
            }
            float cx = torch_sum(index, sx, n_sensed, M) / (float)n_sensed;
            float cy = torch_sum(index, sy, n_sensed, M) / (float)n_sensed;
            float speed = max_speed[r] < 1e-12f ? 1e-12f : max_speed[r];
            float forward = full_speed ? 1.0f : norm2(cx, cy) / speed;
            heading_action(cx, cy, robot_heading[i], forward, pi, two_pi, actions + 2 * i);
        }
    }
    free(work);
    free(index);
    return 0;
}

/* acmommt.py target_force at x (distance / range): -1 rising to 0 at repel_until, to 1 at
   full_from (rising = (x - repel_until) / span, span = full_from - repel_until as float32),
   1 up to the range, 0 beyond. */
static inline float target_force(float x, float repel_until, float full_from, float span) {
    if (!(x <= 1.0f)) return 0.0f;
    if (x < repel_until) return x / repel_until + -1.0f;
    if (x < full_from) return (x - repel_until) / span;
    return 1.0f;
}

/* acmommt.py robot_force: -1 up to full_until, then -1 + (x - full_until) / span, at most 0. */
static inline float robot_force(float x, float full_until, float span) {
    float force = x <= full_until ? -1.0f : -1.0f + (x - full_until) / span;
    return force > 0.0f ? 0.0f : force;
}

/* ACMOMMTPolicy.act for environments [e0, e1), params = (target_repel_until, target_full_from,
   target span, robot_full_until, robot span, robot_weight, shared_target_weight) as float32.
   Robot r's move direction: the sum over targets of weight * target_force * unit offset (the
   weight shared_target_weight when a robot r senses is nearer to the target, else 1; 0 for
   targets r does not sense), plus robot_weight times the sum over robots of robot_force * unit
   offset (0 for robots r does not sense); forward = the direction's norm. A robot that senses
   nothing takes its wander action (wander, held, env0: as lq_center_of_gravity's). Returns 0,
   or -1 without memory. */
int64_t lq_acmommt(int64_t e0, int64_t e1, int64_t R, int64_t M, const float* robot_pos, const float* robot_heading,
                   const float* target_pos, const float* sensor_range, const float* params, uint32_t wander_prefix,
                   int64_t env0, float p_change, const float* held, float* wander, float pi, float two_pi,
                   float* actions) {
    const float repel_until = params[0], full_from = params[1], target_span = params[2];
    const float full_until = params[3], robot_span = params[4], robot_weight = params[5], shared_weight = params[6];
    int64_t terms = padded(M > R ? M : R);
    float* work = (float*)malloc(sizeof(float) * (10 * terms + (R * M > 0 ? R * M : 1)));
    int64_t* index = (int64_t*)malloc(sizeof(int64_t) * 2 * terms);
    if (!work || !index) { free(work); free(index); return -1; }
    float* distances = work + 10 * terms;  /* (R, M) of the environment, computed when first needed (< 0: not yet) */
    float *rx = work, *ry = rx + terms, *tx = ry + terms, *ty = tx + terms, *td = ty + terms, *tdist = td + terms;
    float *rxs = tdist + terms, *rys = rxs + terms, *txs = rys + terms, *tys = txs + terms;
    int64_t *neighbours = index, *targets = index + terms;
    for (int64_t e = e0; e < e1; e++) {
        const float *rp = robot_pos + e * R * 2, *tp = target_pos + e * M * 2;
        uint32_t env_state = mix32(wander_prefix ^ (uint32_t)(env0 + e));
        split_points(rp, R, rxs, rys);
        split_points(tp, M, txs, tys);
        for (int64_t k = 0; k < R * M; k++) distances[k] = -1.0f;
        for (int64_t r = 0; r < R; r++) {
            int64_t i = e * R + r;
            float x = rp[2 * r], y = rp[2 * r + 1], range = sensor_range[r];
            wander_action(env_state, r, p_change, held ? held + 2 * i : NULL, wander + 2 * i);
            int64_t n_neighbours = sensed_points(rxs, rys, R, r, x, y, range, neighbours, rx, ry, td);
            int64_t n_targets = sensed_points(txs, tys, M, -1, x, y, range, targets, tx, ty, tdist);
            if (!n_targets && !n_neighbours) {
                actions[2 * i] = wander[2 * i];
                actions[2 * i + 1] = wander[2 * i + 1];
                continue;
            }
            /* The robots' terms: robot_force * unit offset (td holds their distances until here). */
            for (int64_t k = 0; k < n_neighbours; k++) {
                float d = td[k], magnitude = robot_force(d / range, full_until, robot_span), safe = d < 1e-9f ? 1e-9f : d;
                rx[k] = magnitude * (rx[k] / safe);
                ry[k] = magnitude * (ry[k] / safe);
            }
            /* The targets' terms: weight * target_force * unit offset, the weight shared_weight
               when a robot r senses is nearer to the target (its distance as torch's (E, R, M)
               one; at least each |offset component|, so only robots inside the box of d may be). */
            for (int64_t k = 0; k < n_targets; k++) {
                int64_t m = targets[k];
                float d = tdist[k];
                int shared = 0;
                for (int64_t l = 0; l < n_neighbours && !shared; l++) {
                    int64_t o = neighbours[l];
                    float ox = tp[2 * m] - rp[2 * o], oy = tp[2 * m + 1] - rp[2 * o + 1];
                    if ((fabsf(ox) > d || fabsf(oy) > d) && d >= 1.1e-19f) continue;  /* (no underflow) */
                    float* other = distances + o * M + m;
                    if (*other < 0.0f) *other = norm2(ox, oy);
                    shared = *other < d;
                }
                float magnitude = (shared ? shared_weight : 1.0f) * target_force(d / range, repel_until, full_from,
                                                                                  target_span);
                float safe = d < 1e-9f ? 1e-9f : d;
                tx[k] = magnitude * (tx[k] / safe);
                ty[k] = magnitude * (ty[k] / safe);
            }
            float force_x = torch_sum(targets, tx, n_targets, M) +
                            torch_sum(neighbours, rx, n_neighbours, R) * robot_weight;
            float force_y = torch_sum(targets, ty, n_targets, M) +
                            torch_sum(neighbours, ry, n_neighbours, R) * robot_weight;
            heading_action(force_x, force_y, robot_heading[i], norm2(force_x, force_y), pi, two_pi, actions + 2 * i);
        }
    }
    free(work);
    free(index);
    return 0;
}
