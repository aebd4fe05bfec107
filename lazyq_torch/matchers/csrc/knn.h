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
const char* lq_simd_path(void);
int64_t lq_block_columns(const float* P, int64_t D, int64_t nblocks, uint64_t* cols);
int64_t lq_l1_topk(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n,
                   int64_t b0, int64_t b1, int64_t w, float* out_d, int64_t* out_i);
int64_t lq_l1_dense(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n, float* out);
int64_t lq_l1_select(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n, int64_t w,
                     float* out_d, int64_t* out_i);
int64_t lq_unique_rows(const float* X, int64_t n, int64_t d, int64_t* inverse, int64_t* first);
int64_t lq_unique_rows_sorted(const float* X, int64_t n, int64_t d, int64_t* inverse, int64_t* first);
int64_t lq_select_ties(const float* Dm, int64_t nq, int64_t n, int64_t w, int64_t random, uint32_t sa, uint32_t sb,
                       const int64_t* rows, float* out_d, int64_t* out_i);
int64_t lq_select_ties_few(const float* Dm, int64_t nq, int64_t n, int64_t w, int64_t mode, const int64_t* seeds,
                           const int64_t* rows, float* out_d, int64_t* out_i);
int64_t lq_search_ties(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n, const uint64_t* cols,
                       int64_t k, int64_t random, uint32_t sa, uint32_t sb, const int64_t* rows, float* out_d,
                       int64_t* out_i);

/* ------------------------------------------------------------------ random tie keys
   lazyq_torch.matchers.ties: row r of a search call with seeds (a, b) gives entry i the key
     key = sponge(a, r, i) << 31 | sponge(b, r, i) >> 1,  sponge(s, r, i) = mix32(mix32(h(s) ^ r) ^ i),
   h(s) = mix32(s * 0x9E3779B9 + 0x632BE5AB) (lazyq_torch.hashing.counter_hash), rows and indices
   modulo 2^32; each row returns its first w entries by (distance, key, index) ("random") or by
   (distance, index) ("index"). */
static inline uint32_t seed_state(uint32_t s) { return mix32(s * 0x9E3779B9u + 0x632BE5ABu); }

typedef struct { uint32_t a, b; int random; } tie_row;

static inline tie_row tie_row_of(int random, uint32_t ha, uint32_t hb, uint64_t r) {
    tie_row t = { mix32(ha ^ (uint32_t)r), mix32(hb ^ (uint32_t)r), random };
    return t;
}

static inline uint64_t tie_key(tie_row t, int64_t i) {
    uint32_t u = (uint32_t)i;
    return ((uint64_t)mix32(t.a ^ u) << 31) | (uint64_t)(mix32(t.b ^ u) >> 1);
}

typedef struct { float d; int64_t i; uint64_t key; } tentry;

static inline int tentry_lt(tentry x, tentry y) {
    if (x.d != y.d) return x.d < y.d;
    if (x.key != y.key) return x.key < y.key;
    return x.i < y.i;
}

/* Insert e into the ascending buf[lo..m) (m < capacity). */
static inline void tentry_insert(tentry* buf, int64_t lo, int64_t m, tentry e) {
    int64_t j = m;
    while (j > lo && tentry_lt(e, buf[j - 1])) { buf[j] = buf[j - 1]; j--; }
    buf[j] = e;
}

/* acc[g] = distances of queries q + g D (g < G) to the 16 keys of block kb, one part of
   PART_LANES lanes at a time (lazyq_simd.h: parts), so that the G accumulators of a part stay in
   registers (G whole vectors would not fit in 16 AVX2 or SSE2 registers); every lane's sum is
   still in dimension order. The queries come broadcast (qb: broadcast_queries), so each term is
   one load of qb, not a broadcast (which takes a vector pipe on AVX2 machines), and is |k - q|:
   the same bits as |q - k| (the rounded difference only changes sign; q == k gives +0 either
   way). */
#define QB_MAX_D 64
static inline void broadcast_queries(const float* q, int64_t D, int G, float* qb) {
    for (int64_t t = 0; t < G * D; t++)
        for (int l = 0; l < PART_LANES; l++) qb[t * PART_LANES + l] = q[t];
}

static inline __attribute__((always_inline)) void block_l1_qb(const float* qb, int64_t D, const float* kb, int G,
                                                              vec* acc) {
    float sums[8 * LANES];
    for (int p = 0; p < LANES; p += PART_LANES) {
        part a[8];
        for (int g = 0; g < G; g++) a[g] = PZERO();
        for (int64_t j = 0; j < D; j++) {
            part kv = PLOAD(kb + j * LANES + p);
#pragma GCC unroll 8
            for (int g = 0; g < G; g++) a[g] = PADD(a[g], PSUB_ABS(kv, PLOAD(qb + (g * D + j) * PART_LANES)));
        }
        for (int g = 0; g < G; g++) PSTORE(sums + g * LANES + p, a[g]);
    }
    for (int g = 0; g < G; g++) acc[g] = VLOAD(sums + g * LANES);
}

/* block_l1_qb over the components in dims only (a bit set, ascending): exact whenever every
   component left out is +-0 in all G queries and in all 16 keys (its terms |0 - 0| = +0 would
   leave acc unchanged). */
static inline __attribute__((always_inline)) void block_l1_dims_qb(const float* qb, int64_t D, const float* kb,
                                                                   int G, uint64_t dims, vec* acc) {
    float sums[8 * LANES];
    for (int p = 0; p < LANES; p += PART_LANES) {
        part a[8];
        for (int g = 0; g < G; g++) a[g] = PZERO();
        for (uint64_t left = dims; left; left &= left - 1) {
            int64_t j = __builtin_ctzll(left);
            part kv = PLOAD(kb + j * LANES + p);
#pragma GCC unroll 8
            for (int g = 0; g < G; g++) a[g] = PADD(a[g], PSUB_ABS(kv, PLOAD(qb + (g * D + j) * PART_LANES)));
        }
        for (int g = 0; g < G; g++) PSTORE(sums + g * LANES + p, a[g]);
    }
    for (int g = 0; g < G; g++) acc[g] = VLOAD(sums + g * LANES);
}

/* Queries wider than QB_MAX_D: broadcast in the loop. */
static inline __attribute__((always_inline)) void block_l1_wide(const float* q, int64_t D, const float* kb, int G,
                                                                vec* acc) {
    float sums[8 * LANES];
    for (int p = 0; p < LANES; p += PART_LANES) {
        part a[8];
        for (int g = 0; g < G; g++) a[g] = PZERO();
        for (int64_t j = 0; j < D; j++) {
            part kv = PLOAD(kb + j * LANES + p);
#pragma GCC unroll 8
            for (int g = 0; g < G; g++) a[g] = PADD(a[g], PSUB_ABS(kv, PSET1(q[g * D + j])));
        }
        for (int g = 0; g < G; g++) PSTORE(sums + g * LANES + p, a[g]);
    }
    for (int g = 0; g < G; g++) acc[g] = VLOAD(sums + g * LANES);
}

/* A scan's queries as the block scans take them (QUERIES_PREPARE in the scan, then BLOCK_L1 per
   block: over the components dims with cols, else all): broadcast into a buffer on the stack
   when D <= QB_MAX_D. */
#define QUERIES_PREPARE(q, D, G) \
    float qb_[8 * QB_MAX_D * PART_LANES]; \
    int qb_ok_ = (D) <= QB_MAX_D; \
    if (qb_ok_) broadcast_queries((q), (D), (G), qb_)
#define BLOCK_L1(q, D, kb, G, cols, dims, acc) \
    do { \
        if (!qb_ok_) block_l1_wide((q), (D), (kb), (G), (acc)); \
        else if (cols) block_l1_dims_qb(qb_, (D), (kb), (G), (dims), (acc)); \
        else block_l1_qb(qb_, (D), (kb), (G), (acc)); \
    } while (0)

/* Bit j set when component j of some of the G queries q (G, D) is nonzero (D <= 64). */
static inline uint64_t query_columns(const float* q, int64_t D, int G) {
    uint64_t m = 0;
    for (int g = 0; g < G; g++)
        for (int64_t j = 0; j < D; j++) m |= (uint64_t)(q[g * D + j] != 0.0f) << j;
    return m;
}

/* Every distance of the G queries q to the keys of blocks [b0, b1): out (G, n). With cols
   (lq_block_columns), the components zero in the G queries and in a whole block are skipped: the
   same values bit for bit, in a fraction of the time on sparse situations. */
static inline __attribute__((always_inline)) void dense_scan(
    int G, const float* q, int64_t D, const float* P, int64_t n, int64_t b0, int64_t b1, const uint64_t* cols,
    float* out)
{
    vec acc[8];
    float tmp[LANES];
    uint64_t qcols = cols ? query_columns(q, D, G) : 0;
    QUERIES_PREPARE(q, D, G);
    for (int64_t b = b0; b < b1; b++) {
        BLOCK_L1(q, D, P + b * D * LANES, G, cols, qcols | cols[b], acc);
        int64_t base = b * LANES, count = n - base < LANES ? n - base : LANES;
        for (int g = 0; g < G; g++) {
            if (count == LANES) { VSTORE(out + g * n + base, acc[g]); continue; }
            VSTORE(tmp, acc[g]);
            memcpy(out + g * n + base, tmp, sizeof(float) * count);
        }
    }
}

#endif /* LAZYQ_KNN_H */
