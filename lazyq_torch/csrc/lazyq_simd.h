/* Shared by the compiled kernels of lazyq_torch (DESIGN §8): the vector type and its
   operations, the top-w heaps and sorted lists of the exact searches, and the 32-bit mix of the
   counter-based hash. Every function is static inline: each library compiles what it uses.

   The arithmetic is IEEE float32 in a fixed order, with or without AVX-512 (the libraries are
   built with -fno-fast-math -ffp-contract=off), so results are the same bit for bit on every
   machine that builds them. */
#ifndef LAZYQ_SIMD_H
#define LAZYQ_SIMD_H

#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif

#define LANES 16
#define NO_INDEX INT64_MAX

/* ------------------------------------------------------------------ vectors
   One AVX-512 register of 16 float32 lanes, or a plain array the compiler may vectorize. */
#if defined(__AVX512F__)
typedef __m512 vec;
#define VZERO() _mm512_setzero_ps()
#define VLOAD(p) _mm512_loadu_ps(p)
#define VSET1(x) _mm512_set1_ps(x)
#define VABSDIFF(a, b) _mm512_abs_ps(_mm512_sub_ps((a), (b)))
#define VADD(a, b) _mm512_add_ps((a), (b))
typedef __mmask16 lanemask;
#define VLESS(valid, a, x) _mm512_mask_cmp_ps_mask((valid), (a), _mm512_set1_ps(x), _CMP_LT_OQ)
#define VSTORE(p, a) _mm512_storeu_ps((p), (a))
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
static inline void VSTORE(float* p, vec a) { memcpy(p, a.v, sizeof a.v); }
#endif

/* The lanes of a block starting at entry base that hold one of the n entries. */
static inline lanemask valid_lanes(int64_t base, int64_t n) {
    int64_t left = n - base;
    return left >= LANES ? (lanemask)0xFFFF : (lanemask)((1u << left) - 1u);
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

#if defined(__AVX512F__)
static inline float sl_offer(float* ld, int32_t* li, int64_t w, float v, int32_t index) {
    if (!(v < ld[w - 1])) return ld[w - 1];
    const __m512i up = _mm512_set_epi32(14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0, 0);
    __m512 best = _mm512_loadu_ps(ld);
    __m512i best_index = _mm512_loadu_si512((const void*)li);
    __m512 value = _mm512_set1_ps(v);
    __mmask16 after = _mm512_cmp_ps_mask(best, value, _CMP_GT_OQ); /* a suffix of the lanes */
    __mmask16 slot = after & (__mmask16)~(after << 1);
    best = _mm512_mask_blend_ps(after, best, _mm512_permutexvar_ps(up, best));
    best_index = _mm512_mask_blend_epi32(after, best_index, _mm512_permutexvar_epi32(up, best_index));
    best = _mm512_mask_blend_ps(slot, best, value);
    best_index = _mm512_mask_blend_epi32(slot, best_index, _mm512_set1_epi32(index));
    _mm512_storeu_ps(ld, best);
    _mm512_storeu_si512((void*)li, best_index);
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
