/* The exact L1 distance scans of the k-NN kernels (knn.c), shared with the lazy-Q decision
   (lazyq_torch/lazy/csrc/decision.c, which links knn.c too).

   Keys are packed in blocks of 16: P[b][j][l] = key (16 b + l), component j. The distance of a
   query to a key is  acc = 0; for j in 0..D-1: acc = acc + |q_j - k_j|  in float32, in that
   order, for every key: bit-equal keys give bit-equal distances. The scans are static inline
   (always inlined, so each group size G is compiled as a constant). */
#ifndef LAZYQ_KNN_H
#define LAZYQ_KNN_H

#include "lazyq_simd.h"

/* The exported functions of knn.c. */
int64_t lq_has_avx512(void);
int64_t lq_block_columns(const float* P, int64_t D, int64_t nblocks, uint64_t* cols);
int64_t lq_l1_topk(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n,
                   int64_t b0, int64_t b1, int64_t w, float* out_d, int64_t* out_i);
int64_t lq_l1_dense(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n, float* out);
int64_t lq_l1_select(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n, int64_t w,
                     float* out_d, int64_t* out_i);
int64_t lq_unique_rows(const float* X, int64_t n, int64_t d, int64_t* inverse, int64_t* first);
int64_t lq_unique_rows_sorted(const float* X, int64_t n, int64_t d, int64_t* inverse, int64_t* first);

/* acc[g] = distances of queries q + g D (g < G) to the 16 keys of block kb. */
static inline __attribute__((always_inline)) void block_l1(const float* q, int64_t D, const float* kb, int G,
                                                           vec* acc) {
    for (int g = 0; g < G; g++) acc[g] = VZERO();
    for (int64_t j = 0; j < D; j++) {
        vec kv = VLOAD(kb + j * LANES);
#pragma GCC unroll 8
        for (int g = 0; g < G; g++) acc[g] = VADD(acc[g], VABSDIFF(VSET1(q[g * D + j]), kv));
    }
}

/* block_l1 over the components in dims only (a bit set, ascending): exact whenever every
   component left out is +-0 in all G queries and in all 16 keys (its terms |0 - 0| = +0 would
   leave acc unchanged). */
static inline __attribute__((always_inline)) void block_l1_dims(const float* q, int64_t D, const float* kb, int G,
                                                                uint64_t dims, vec* acc) {
    for (int g = 0; g < G; g++) acc[g] = VZERO();
    while (dims) {
        int64_t j = __builtin_ctzll(dims);
        dims &= dims - 1;
        vec kv = VLOAD(kb + j * LANES);
#pragma GCC unroll 8
        for (int g = 0; g < G; g++) acc[g] = VADD(acc[g], VABSDIFF(VSET1(q[g * D + j]), kv));
    }
}

/* Bit j set when component j of some of the G queries q (G, D) is nonzero (D <= 64). */
static inline uint64_t query_columns(const float* q, int64_t D, int G) {
    uint64_t m = 0;
    for (int g = 0; g < G; g++)
        for (int64_t j = 0; j < D; j++) m |= (uint64_t)(q[g * D + j] != 0.0f) << j;
    return m;
}

static inline __attribute__((always_inline)) void dense_scan(
    int G, const float* q, int64_t D, const float* P, int64_t n, int64_t b0, int64_t b1, float* out)
{
    vec acc[8];
    float tmp[LANES];
    for (int64_t b = b0; b < b1; b++) {
        block_l1(q, D, P + b * D * LANES, G, acc);
        int64_t base = b * LANES, count = n - base < LANES ? n - base : LANES;
        for (int g = 0; g < G; g++) {
            if (count == LANES) { VSTORE(out + g * n + base, acc[g]); continue; }
            VSTORE(tmp, acc[g]);
            memcpy(out + g * n + base, tmp, sizeof(float) * count);
        }
    }
}

/* dense_scan skipping the components that are zero in the G queries and in a whole block
   (cols: lq_block_columns): the same values bit for bit, in a fraction of the time on sparse
   situations. */
static inline __attribute__((always_inline)) void sparse_scan(
    int G, const float* q, int64_t D, const float* P, int64_t n, int64_t b0, int64_t b1, const uint64_t* cols,
    float* out)
{
    vec acc[8];
    float tmp[LANES];
    uint64_t qcols = query_columns(q, D, G);
    for (int64_t b = b0; b < b1; b++) {
        block_l1_dims(q, D, P + b * D * LANES, G, qcols | cols[b], acc);
        int64_t base = b * LANES, count = n - base < LANES ? n - base : LANES;
        for (int g = 0; g < G; g++) {
            if (count == LANES) { VSTORE(out + g * n + base, acc[g]); continue; }
            VSTORE(tmp, acc[g]);
            memcpy(out + g * n + base, tmp, sizeof(float) * count);
        }
    }
}


#endif /* LAZYQ_KNN_H */
