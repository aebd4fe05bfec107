/* Shared by the compiled kernels of lazyq_torch (docs/design.md §8): the vector type and its
   operations, the top-w heaps and sorted lists of the exact searches, and the 32-bit mix of the
   counter-based hash. Every function is static inline: each library compiles what it uses.

   The arithmetic is IEEE float32 in a fixed order on every SIMD path (the libraries are built
   with -fno-fast-math -ffp-contract=off; the one explicit fma, AVX2's q - k, rounds exactly as
   the subtraction), so results are the same bit for bit on every machine that builds them. */
#ifndef LAZYQ_SIMD_H
#define LAZYQ_SIMD_H

#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>
/* ------------------------------------------------------------------ the SIMD path
   Chosen at build time by the preprocessor, best first (lq_simd_path() names it):
     avx2    two AVX2 registers of 8 lanes (__AVX2__, also with AVX-512: no AVX-512 code here),
             lane masks by compare + movemask;
     vector  GCC / clang vector extensions (16 lanes, parts of 4), which compilers map to SSE2
             on plain x86-64, NEON on ARM, ...;
     scalar  a plain struct of 16 floats and loops (any C11 compiler).
   -DLQ_FORCE_VECTOR or -DLQ_FORCE_SCALAR (in LAZYQ_CFLAGS) picks a lower path, to test that
   every path gives the same results bit for bit (tests/test_portability.py). */
#if defined(__AVX2__) && !defined(LQ_FORCE_VECTOR) && !defined(LQ_FORCE_SCALAR)
#define LQ_SIMD_AVX2 1
#define LQ_SIMD_PATH "avx2"
#elif defined(__GNUC__) && !defined(LQ_FORCE_SCALAR)
#define LQ_SIMD_VECTOR 1
#define LQ_SIMD_PATH "vector"
#else
#define LQ_SIMD_SCALAR 1
#define LQ_SIMD_PATH "scalar"
#endif
#if defined(LQ_SIMD_AVX2)
#include <immintrin.h>
#elif defined(LQ_SIMD_VECTOR) && defined(__SSE__)
#include <xmmintrin.h>
#endif
#if defined(LQ_SIMD_VECTOR) && defined(__GNUC__) && !defined(__clang__)
/* 64-byte vectors without AVX-512: GCC notes an ABI change for non-inline functions; every
   function taking them here is static inline. */
#pragma GCC diagnostic ignored "-Wpsabi"
#endif

/* Each library defines, in one of its files, the function naming the path it was built with. */
#define LQ_DEFINE_SIMD_PATH const char* lq_simd_path(void) { return LQ_SIMD_PATH; }

#define LANES 16
#define NO_INDEX INT64_MAX

/* ------------------------------------------------------------------ vectors
   vec: 16 float32 lanes; lanemask: one bit per lane. VABSDIFF(a, b) = |a - b| (the rounded
   difference, its sign bit cleared), VLESS(valid, a, x) = the valid lanes with a < x, VLESS_EQ
   with a <= x (ordered: NaN lanes are never set); VMIN(a, b) = a < b ? a : b lane by lane (as
   minps: b when they are equal or one is NaN). */
#if defined(LQ_SIMD_AVX2)
typedef struct { __m256 lo, hi; } vec;
typedef uint32_t lanemask;
static inline __m256 abs256(__m256 a) { return _mm256_andnot_ps(_mm256_set1_ps(-0.0f), a); }
static inline vec VZERO(void) { vec r = { _mm256_setzero_ps(), _mm256_setzero_ps() }; return r; }
static inline vec VLOAD(const float* p) { vec r = { _mm256_loadu_ps(p), _mm256_loadu_ps(p + 8) }; return r; }
static inline vec VSET1(float x) { vec r = { _mm256_set1_ps(x), _mm256_set1_ps(x) }; return r; }
static inline vec VABSDIFF(vec a, vec b) {
    vec r = { abs256(_mm256_sub_ps(a.lo, b.lo)), abs256(_mm256_sub_ps(a.hi, b.hi)) }; return r;
}
static inline vec VADD(vec a, vec b) { vec r = { _mm256_add_ps(a.lo, b.lo), _mm256_add_ps(a.hi, b.hi) }; return r; }
static inline lanemask vmask256(__m256 lo, __m256 hi) {
    return (lanemask)_mm256_movemask_ps(lo) | ((lanemask)_mm256_movemask_ps(hi) << 8);
}
static inline lanemask VLESS(lanemask valid, vec a, float x) {
    __m256 vx = _mm256_set1_ps(x);
    return vmask256(_mm256_cmp_ps(a.lo, vx, _CMP_LT_OQ), _mm256_cmp_ps(a.hi, vx, _CMP_LT_OQ)) & valid;
}
static inline lanemask VLESS_EQ(lanemask valid, vec a, float x) {
    __m256 vx = _mm256_set1_ps(x);
    return vmask256(_mm256_cmp_ps(a.lo, vx, _CMP_LE_OQ), _mm256_cmp_ps(a.hi, vx, _CMP_LE_OQ)) & valid;
}
static inline void VSTORE(float* p, vec a) { _mm256_storeu_ps(p, a.lo); _mm256_storeu_ps(p + 8, a.hi); }
static inline vec VMIN(vec a, vec b) { vec r = { _mm256_min_ps(a.lo, b.lo), _mm256_min_ps(a.hi, b.hi) }; return r; }
#elif defined(LQ_SIMD_VECTOR)
typedef float vec __attribute__((vector_size(64)));
typedef uint32_t vecu __attribute__((vector_size(64)));
typedef int32_t veci __attribute__((vector_size(64)));
typedef uint32_t lanemask;
static inline vec VZERO(void) { vec r = {0}; return r; }
static inline vec VLOAD(const float* p) { vec r; memcpy(&r, p, sizeof r); return r; }
static inline vec VSET1(float x) { vec r = {x, x, x, x, x, x, x, x, x, x, x, x, x, x, x, x}; return r; }
static inline vec VABSDIFF(vec a, vec b) { return (vec)((vecu)(a - b) & 0x7FFFFFFFu); }
static inline vec VADD(vec a, vec b) { return a + b; }
static inline lanemask vmask(veci m) {  /* lanes of -1 -> bits */
    const veci bit = {1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192, 16384, 32768};
    veci b = m & bit;
    lanemask r = 0;
    for (int l = 0; l < LANES; l++) r |= (lanemask)b[l];
    return r;
}
static inline lanemask VLESS(lanemask valid, vec a, float x) { return vmask(a < VSET1(x)) & valid; }
static inline lanemask VLESS_EQ(lanemask valid, vec a, float x) { return vmask(a <= VSET1(x)) & valid; }
static inline void VSTORE(float* p, vec a) { memcpy(p, &a, sizeof a); }
static inline vec VMIN(vec a, vec b) {  /* a < b ? a : b, lane by lane (as minps) */
    veci m = a < b;
    return (vec)(((veci)a & m) | ((veci)b & ~m));
}
#else
typedef struct { float v[LANES]; } vec;
static inline vec VZERO(void) { vec r; for (int l = 0; l < LANES; l++) r.v[l] = 0.0f; return r; }
static inline vec VLOAD(const float* p) { vec r; memcpy(r.v, p, sizeof r.v); return r; }
static inline vec VSET1(float x) { vec r; for (int l = 0; l < LANES; l++) r.v[l] = x; return r; }
static inline vec VABSDIFF(vec a, vec b) {
    vec r; for (int l = 0; l < LANES; l++) r.v[l] = fabsf(a.v[l] - b.v[l]); return r;
}
static inline vec VADD(vec a, vec b) { vec r; for (int l = 0; l < LANES; l++) r.v[l] = a.v[l] + b.v[l]; return r; }
typedef uint32_t lanemask;
static inline lanemask VLESS(lanemask valid, vec a, float x) {
    lanemask m = 0; for (int l = 0; l < LANES; l++) if (a.v[l] < x) m |= 1u << l; return m & valid;
}
static inline lanemask VLESS_EQ(lanemask valid, vec a, float x) {
    lanemask m = 0; for (int l = 0; l < LANES; l++) if (a.v[l] <= x) m |= 1u << l; return m & valid;
}
static inline void VSTORE(float* p, vec a) { memcpy(p, a.v, sizeof a.v); }
static inline vec VMIN(vec a, vec b) {
    vec r; for (int l = 0; l < LANES; l++) r.v[l] = a.v[l] < b.v[l] ? a.v[l] : b.v[l]; return r;
}
#endif

/* ------------------------------------------------------------------ parts
   A block's 16 lanes as NPARTS = LANES / PART_LANES registers of the machine (two AVX2 ones,
   four 128-bit ones (SSE2, NEON), or single floats), so that the distance scans keep one
   accumulator per query and part in registers (knn.h: block_l1): part = the register type,
   PLOAD / PSTORE at any float address, PSUB_ABS(q, k) = |q - k|, PADD, PMIN(a, b) = a < b ? a : b
   (as minps), PMUL_ADD(a, b, c) = a b + c for an exact product a b (an fma with FMA, on the
   multiply pipes; else a multiply and an add: the same bits); pmask: the lanes of a compare, PLE(a, b): a <= b (ordered), POR,
   PANY (some lane set), PBITS (bit l for lane l); PKEEP(v): v stays in a register (one load
   used twice, not folded into each use). */
#if defined(LQ_SIMD_AVX2)
typedef __m256 part;
#define PART_LANES 8
#define PZERO() _mm256_setzero_ps()
#define PLOAD(p) _mm256_loadu_ps(p)
#define PSET1(x) _mm256_set1_ps(x)
#if defined(__FMA__)
/* a - b as fma(b, -1, a): the exact product -b plus a, rounded once, is a - b rounded, bit for
   bit (zeros included: both give +0 for a == b, -0 only for a = -0, b = +0). It runs on the
   multiply pipes, leaving the add pipes to the sums (Zen 3: 15-20% faster scans than vsubps). */
#define PSUB_ABS(a, b) abs256(_mm256_fmadd_ps((b), _mm256_set1_ps(-1.0f), (a)))
#else
#define PSUB_ABS(a, b) abs256(_mm256_sub_ps((a), (b)))
#endif
#define PADD(a, b) _mm256_add_ps((a), (b))
#define PSTORE(p, a) _mm256_storeu_ps((p), (a))
#define PMIN(a, b) _mm256_min_ps((a), (b))
#if defined(__FMA__)
#define PMUL_ADD(a, b, c) _mm256_fmadd_ps((a), (b), (c))
#else
#define PMUL_ADD(a, b, c) _mm256_add_ps(_mm256_mul_ps((a), (b)), (c))
#endif
typedef __m256 pmask;
#define PLE(a, b) _mm256_cmp_ps((a), (b), _CMP_LE_OQ)
#define POR(a, b) _mm256_or_ps((a), (b))
#define PANY(m) (!_mm256_testz_ps((m), (m)))
#define PBITS(m) ((lanemask)_mm256_movemask_ps(m))
#elif defined(LQ_SIMD_VECTOR)
typedef float part __attribute__((vector_size(16)));
typedef uint32_t partu __attribute__((vector_size(16)));
typedef int32_t pmask __attribute__((vector_size(16)));
#define PART_LANES 4
static inline part PZERO(void) { part r = {0}; return r; }
static inline part PLOAD(const float* p) { part r; memcpy(&r, p, sizeof r); return r; }
static inline part PSET1(float x) { part r = {x, x, x, x}; return r; }
static inline part PSUB_ABS(part a, part b) { return (part)((partu)(a - b) & 0x7FFFFFFFu); }
static inline part PADD(part a, part b) { return a + b; }
static inline void PSTORE(float* p, part a) { memcpy(p, &a, sizeof a); }
static inline part PMIN(part a, part b) {
#if defined(__SSE__)
    return _mm_min_ps(a, b);  /* GCC makes the portable form below 4 instructions */
#else
    pmask m = a < b;
    return (part)(((pmask)a & m) | ((pmask)b & ~m));
#endif
}
#define PMUL_ADD(a, b, c) ((a) * (b) + (c))
#define PLE(a, b) ((a) <= (b))
#define POR(a, b) ((a) | (b))
static inline int PANY(pmask m) { return (m[0] | m[1] | m[2] | m[3]) != 0; }
static inline lanemask PBITS(pmask m) { return (lanemask)((m[0] & 1) | (m[1] & 2) | (m[2] & 4) | (m[3] & 8)); }
#else
typedef float part;
typedef int pmask;
#define PART_LANES 1
#define PZERO() 0.0f
#define PLOAD(p) (*(p))
#define PSET1(x) (x)
#define PSUB_ABS(a, b) fabsf((a) - (b))
#define PADD(a, b) ((a) + (b))
#define PSTORE(p, a) (*(p) = (a))
#define PMIN(a, b) ((a) < (b) ? (a) : (b))
#define PMUL_ADD(a, b, c) ((a) * (b) + (c))
#define PLE(a, b) ((a) <= (b))
#define POR(a, b) ((a) | (b))
#define PANY(m) (m)
#define PBITS(m) ((lanemask)(m))
#endif
#define NPARTS (LANES / PART_LANES)
#if defined(__x86_64__) || defined(__i386__)
#define PKEEP(v) __asm__("" : "+x"(v))
#elif defined(__aarch64__)
#define PKEEP(v) __asm__("" : "+w"(v))
#else
#define PKEEP(v) ((void)0)
#endif

/* The lanes of a block starting at entry base that hold one of the n entries. */
static inline lanemask valid_lanes(int64_t base, int64_t n) {
    int64_t left = n - base;
    return left >= LANES ? (lanemask)0xFFFF : (lanemask)((1u << left) - 1u);
}

/* ------------------------------------------------------------------ Python's remainder
   a % b for b > 0 as torch.remainder computes it (the simulator's and the baselines' headings):
   fmodf, exact, taken directly when |a| < 2b (Sterbenz: |a| - b is exact for b <= |a| < 2b). */
static inline float py_remainder(float a, float b) {
    float m, aa = fabsf(a);
    if (aa < b) m = a;
    else if (aa < 2.0f * b) m = a - copysignf(b, a);
    else m = fmodf(a, b);
    if (m != 0.0f && ((b < 0.0f) != (m < 0.0f))) m += b;
    return m;
}

/* ------------------------------------------------------------------ 32-bit mix
   lowbias32 (lazyq_torch.hashing.mix32): the round of the counter-based hash, h = mix32(h ^ c). */
static inline uint32_t mix32(uint32_t x) {
    x ^= x >> 16; x *= 0x7FEB352Du; x ^= x >> 15; x *= 0x846CA68Bu; x ^= x >> 16;
    return x;
}

/* ------------------------------------------------------------------ top-w heaps
   One max-heap of w (distance, index) entries per query, ordered lexicographically, so that
   among equal distances the lowest indices are kept (keys are scanned in increasing index
   order; a new key only enters when strictly nearer than the root). */
static inline int entry_gt(float da, int64_t ia, float db, int64_t ib) {
    return da > db || (da == db && ia > ib);
}

static inline void heap_init(float* hd, int64_t* hi, int64_t w) {
    for (int64_t j = 0; j < w; j++) { hd[j] = INFINITY; hi[j] = NO_INDEX; }
}

static inline void heap_sift_down(float* hd, int64_t* hi, int64_t size, int64_t pos, float d, int64_t i) {
    for (;;) {
        int64_t child = 2 * pos + 1;
        if (child >= size) break;
        if (child + 1 < size && entry_gt(hd[child + 1], hi[child + 1], hd[child], hi[child])) child++;
        if (!entry_gt(hd[child], hi[child], d, i)) break;
        hd[pos] = hd[child]; hi[pos] = hi[child];
        pos = child;
    }
    hd[pos] = d; hi[pos] = i;
}

/* Heap -> ascending (distance, index) rows, padding index -1. */
static inline void heap_finish(float* hd, int64_t* hi, int64_t w) {
    for (int64_t size = w - 1; size > 0; size--) {
        float d = hd[size]; int64_t i = hi[size];
        hd[size] = hd[0]; hi[size] = hi[0];
        heap_sift_down(hd, hi, size, 0, d, i);
    }
    for (int64_t j = 0; j < w; j++) if (hi[j] == NO_INDEX) hi[j] = -1;
}

static inline void heap_offer(float* hd, int64_t* hi, int64_t w, float d, int64_t i) {
    if (d < hd[0]) heap_sift_down(hd, hi, w, 0, d, i);
}

/* ------------------------------------------------------------------ sorted lists (w <= 16)
   For small widths, a list of 16 (distance, index) pairs kept sorted by (distance, index), in
   one vector each: a new pair (always the largest index so far) goes after every entry of equal
   distance; inserting is branch-free. Pairs past w are kept too and simply never returned. */
#define SL 16
static inline void sl_init(float* ld, int32_t* li) {
    for (int j = 0; j < SL; j++) { ld[j] = INFINITY; li[j] = -1; }
}

#if defined(LQ_SIMD_AVX2)
/* The insertion in two halves of 8 lanes: the entries after the slot move up one lane
   (lane 7 of the low half into lane 0 of the high one), the slot gets (v, index). */
static inline __m256i lanes_of_bits(unsigned bits) {  /* lane l all ones when bit l is set (l < 8) */
    const __m256i bit = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    return _mm256_cmpeq_epi32(_mm256_and_si256(_mm256_set1_epi32((int)bits), bit), bit);
}

static inline float sl_offer(float* ld, int32_t* li, int64_t w, float v, int32_t index) {
    if (!(v < ld[w - 1])) return ld[w - 1];
    const __m256i up = _mm256_setr_epi32(0, 0, 1, 2, 3, 4, 5, 6), top = _mm256_set1_epi32(7);
    __m256 d0 = _mm256_loadu_ps(ld), d1 = _mm256_loadu_ps(ld + 8), value = _mm256_set1_ps(v);
    __m256i i0 = _mm256_loadu_si256((const __m256i*)li), i1 = _mm256_loadu_si256((const __m256i*)(li + 8));
    __m256 a0 = _mm256_cmp_ps(d0, value, _CMP_GT_OQ), a1 = _mm256_cmp_ps(d1, value, _CMP_GT_OQ);
    unsigned after = (unsigned)_mm256_movemask_ps(a0) | ((unsigned)_mm256_movemask_ps(a1) << 8);
    unsigned slot = after & ~(after << 1);
    __m256 s0 = _mm256_castsi256_ps(lanes_of_bits(slot & 0xFFu)), s1 = _mm256_castsi256_ps(lanes_of_bits(slot >> 8));
    __m256 u0 = _mm256_permutevar8x32_ps(d0, up);
    __m256 u1 = _mm256_blend_ps(_mm256_permutevar8x32_ps(d1, up), _mm256_permutevar8x32_ps(d0, top), 1);
    __m256i j0 = _mm256_permutevar8x32_epi32(i0, up);
    __m256i j1 = _mm256_blend_epi32(_mm256_permutevar8x32_epi32(i1, up), _mm256_permutevar8x32_epi32(i0, top), 1);
    __m256i vi = _mm256_set1_epi32(index);
    d0 = _mm256_blendv_ps(_mm256_blendv_ps(d0, u0, a0), value, s0);
    d1 = _mm256_blendv_ps(_mm256_blendv_ps(d1, u1, a1), value, s1);
    i0 = _mm256_castps_si256(_mm256_blendv_ps(_mm256_blendv_ps(_mm256_castsi256_ps(i0), _mm256_castsi256_ps(j0), a0),
                                              _mm256_castsi256_ps(vi), s0));
    i1 = _mm256_castps_si256(_mm256_blendv_ps(_mm256_blendv_ps(_mm256_castsi256_ps(i1), _mm256_castsi256_ps(j1), a1),
                                              _mm256_castsi256_ps(vi), s1));
    _mm256_storeu_ps(ld, d0); _mm256_storeu_ps(ld + 8, d1);
    _mm256_storeu_si256((__m256i*)li, i0); _mm256_storeu_si256((__m256i*)(li + 8), i1);
    return ld[w - 1];
}
#else
static inline float sl_offer(float* ld, int32_t* li, int64_t w, float v, int32_t index) {
    if (!(v < ld[w - 1])) return ld[w - 1];
    int j = SL - 1;
    while (j > 0 && ld[j - 1] > v) { ld[j] = ld[j - 1]; li[j] = li[j - 1]; j--; }
    ld[j] = v; li[j] = index;
    return ld[w - 1];
}
#endif

static inline void sl_finish(const float* ld, const int32_t* li, int64_t w, float* out_d, int64_t* out_i) {
    for (int64_t j = 0; j < w; j++) { out_d[j] = ld[j]; out_i[j] = li[j]; }
}

#endif /* LAZYQ_SIMD_H */
