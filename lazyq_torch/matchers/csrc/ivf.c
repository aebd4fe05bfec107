/* Approximate L1 k-NN over an inverted file (lazyq_torch.matchers.kernel_ivf): each query probes
   the lists of its nearest centroids and scans their keys, dense or sparse, with a running
   top-width. The vector type, its operations and the top-w heaps are those of the other
   kernels (lazyq_simd.h), plus an expand of a sparse key's stored components and a <=
   comparison. */
#include "lazyq_simd.h"

#define GROUP 8
/* Sparse blocks summed side by side: their accumulators and value pointers must stay in
   registers: on AVX2 (two ymm a vector, 16 registers) 8 blocks spill them to the stack and 4
   are 1.3x faster (dense blocks, without the pointers, are not). */
#if defined(LQ_SIMD_AVX2)
#define SPARSE_GROUP 4
#else
#define SPARSE_GROUP GROUP
#endif

/* VEXPAND(m, p): the 16 lanes of a sparse key block's component, lane l = the next stored value
   where bit l of m is set (p[number of set bits below l]), +0.0 where it is not. Every path reads
   at most p[0..15], whatever m: V is padded with 16 floats for this over-read. */
#if defined(LQ_SIMD_AVX2)
/* Each half of 8 lanes with mask b (its bits of m): a permute of the 8 floats from its first
   value (the low half's at p, the high half's popcount(m & 0xFF) later, so p[0..15] at most),
   lane l taking expand_index[b]'s byte l: the number of set bits of b below l, or 0x80 where bit l
   is clear, whose sign (bytes sign-extended to 32 bits) then selects +0.0 for that lane. No
   branch, no pdep (microcoded on Zen 1/2), no round trip through memory. */
#define EXP_BIT(b, i) (((b) >> (i)) & 1u)
#define EXP_RANK(b, l) (((l) > 0 ? EXP_BIT(b, 0) : 0u) + ((l) > 1 ? EXP_BIT(b, 1) : 0u) + ((l) > 2 ? EXP_BIT(b, 2) : 0u) + \
                        ((l) > 3 ? EXP_BIT(b, 3) : 0u) + ((l) > 4 ? EXP_BIT(b, 4) : 0u) + ((l) > 5 ? EXP_BIT(b, 5) : 0u) + \
                        ((l) > 6 ? EXP_BIT(b, 6) : 0u))
#define EXP_BYTE(b, l) ((uint64_t)(EXP_BIT(b, l) ? EXP_RANK(b, l) : 0x80u) << (8 * (l)))
#define EXP_ENTRY(b) (EXP_BYTE(b, 0) | EXP_BYTE(b, 1) | EXP_BYTE(b, 2) | EXP_BYTE(b, 3) | \
                      EXP_BYTE(b, 4) | EXP_BYTE(b, 5) | EXP_BYTE(b, 6) | EXP_BYTE(b, 7))
#define EXP_4(b) EXP_ENTRY(b), EXP_ENTRY((b) + 1u), EXP_ENTRY((b) + 2u), EXP_ENTRY((b) + 3u)
#define EXP_16(b) EXP_4(b), EXP_4((b) + 4u), EXP_4((b) + 8u), EXP_4((b) + 12u)
#define EXP_64(b) EXP_16(b), EXP_16((b) + 16u), EXP_16((b) + 32u), EXP_16((b) + 48u)
static const uint64_t expand_index[256] = { EXP_64(0u), EXP_64(64u), EXP_64(128u), EXP_64(192u) };

static inline __m256 expand8(unsigned b, const float* p) {
    __m256i index = _mm256_cvtepi8_epi32(_mm_loadl_epi64((const __m128i*)(expand_index + b)));
    __m256 moved = _mm256_permutevar8x32_ps(_mm256_loadu_ps(p), index);
    return _mm256_blendv_ps(moved, _mm256_setzero_ps(), _mm256_castsi256_ps(index));
}

static inline vec VEXPAND(unsigned m, const float* p) {
    vec r = { expand8(m & 0xFFu, p), expand8((m >> 8) & 0xFFu, p + __builtin_popcount(m & 0xFFu)) };
    return r;
}
#else
/* Lane by lane without a branch: p[c] is read whatever the bit (c <= l <= 15), then kept or not. */
static inline vec VEXPAND(unsigned m, const float* p) {
    float r[LANES]; unsigned c = 0;
    for (int l = 0; l < LANES; l++) {
        unsigned bit = (m >> l) & 1u;
        float x = p[c];
        r[l] = bit ? x : 0.0f;
        c += bit;
    }
    return VLOAD(r);
}
#endif

/* The SIMD path compiled (lazyq_simd.h). */
LQ_DEFINE_SIMD_PATH

/* A query's heap of its w best (distance, index) entries (lazyq_simd.h) and its root, the admission bound. */
typedef struct { float* hd; int64_t* hi; int64_t w; float bound; int64_t bound_index; } probe_top;

/* Offer the lanes of `acc` (keys ids[0..15]) whose distance may enter the top-w. */
static inline void offer(probe_top* t, vec acc, lanemask valid, const int64_t* ids) {
    lanemask m = VLESS_EQ(valid, acc, t->bound);
    if (!m) return;
    float tmp[LANES];
    VSTORE(tmp, acc);
    do {
        int l = __builtin_ctz((unsigned)m);
        m &= m - 1;
        float d = tmp[l];
        int64_t index = ids[l];
        if (d < t->bound || (d == t->bound && index < t->bound_index)) {
            heap_sift_down(t->hd, t->hi, t->w, 0, d, index);
            t->bound = t->hd[0]; t->bound_index = t->hi[0];
        }
    } while (m);
}

/* Top-w by (distance, original index) of each query over the keys of its probed lists.

   Keys are in blocks of 16, list L in blocks [list_blocks[L], list_blocks[L + 1]) holding
   list_sizes[L] keys (lanes past them are never offered); ids[16 b + l]: the original index of
   lane l of block b. Dense layout: P (blocks, D, 16). Sparse layout (keys mostly zero): for
   block b and component j a 16-bit mask M[b D + j] of the lanes that are not zero, whose values
   are V[voff[b] ...] in (component, lane) order; the zeros are expanded back, so both layouts
   give the same sums. probes: (nq, nprobe) list ids (negative: skipped). The distance is
   acc = 0; for j in 0..D-1: acc = acc + |q_j - k_j| in float32, in that order (the order of the
   library's other L1 kernels); GROUP blocks are summed side by side, each key still in that
   order. out_d, out_i: (nq, w) ascending by (distance, index), padded with (+inf, -1). */
/* Sums of G blocks side by side (G independent chains of additions hide their latency), then
   offers of their lanes. */
static inline __attribute__((always_inline)) void scan_group(
    const int G, const int sparse, const float* q, int64_t D, const float* P, const uint16_t* M, const float* V,
    const int64_t* voff, const int64_t* blocks, const lanemask* valid, const int64_t* ids, probe_top* t)
{
    vec acc[GROUP];
    for (int g = 0; g < G; g++) acc[g] = VZERO();
    if (sparse) {
        const uint16_t* mk[GROUP];
        const float* vp[GROUP];
        for (int g = 0; g < G; g++) { mk[g] = M + blocks[g] * D; vp[g] = V + voff[blocks[g]]; }
        for (int64_t j = 0; j < D; j++) {
            vec qj = VSET1(q[j]);
            unsigned any = 0;
            for (int g = 0; g < G; g++) any |= mk[g][j];
            if (!any) {
                /* Component j is zero in every key of the G blocks (a ring a memory never senses,
                   e.g. the robots ring of one-robot worlds): |q_j - 0| = |q_j| for every lane, the
                   bits the expand of an empty mask gives, without the expands. */
                vec zq = VABSDIFF(qj, VZERO());
                for (int g = 0; g < G; g++) acc[g] = VADD(acc[g], zq);
                continue;
            }
            for (int g = 0; g < G; g++) {
                unsigned m = mk[g][j];
                acc[g] = VADD(acc[g], VABSDIFF(qj, VEXPAND(m, vp[g])));
                vp[g] += __builtin_popcount(m);
            }
        }
    } else {
        const float* kb[GROUP];
        for (int g = 0; g < G; g++) kb[g] = P + blocks[g] * D * LANES;
        for (int64_t j = 0; j < D; j++) {
            vec qj = VSET1(q[j]);
            for (int g = 0; g < G; g++) acc[g] = VADD(acc[g], VABSDIFF(qj, VLOAD(kb[g] + j * LANES)));
        }
    }
    for (int g = 0; g < G; g++) offer(t, acc[g], valid[g], ids + blocks[g] * LANES);
}

/* Distances of q to the nc centroids packed in PC (blocks of 16), GROUP blocks at a time. */
static void centroid_distances(const float* q, int64_t D, const float* PC, int64_t nc, float* out) {
    int64_t nb = (nc + LANES - 1) / LANES, b = 0;
    for (; b + GROUP <= nb; b += GROUP) {
        vec acc[GROUP];
        for (int g = 0; g < GROUP; g++) acc[g] = VZERO();
        const float* kb = PC + b * D * LANES;
        for (int64_t j = 0; j < D; j++) {
            vec qj = VSET1(q[j]);
            for (int g = 0; g < GROUP; g++) acc[g] = VADD(acc[g], VABSDIFF(qj, VLOAD(kb + (g * D + j) * LANES)));
        }
        for (int g = 0; g < GROUP; g++) VSTORE(out + (b + g) * LANES, acc[g]);
    }
    for (; b < nb; b++) {
        vec acc = VZERO();
        const float* kb = PC + b * D * LANES;
        for (int64_t j = 0; j < D; j++) acc = VADD(acc, VABSDIFF(VSET1(q[j]), VLOAD(kb + j * LANES)));
        VSTORE(out + b * LANES, acc);
    }
}

static inline __attribute__((always_inline)) int64_t ivf_search(
    const int sparse, const float* Q, int64_t nq, int64_t D, const float* PC, int64_t nlist, int64_t nprobe,
    const float* P, const uint16_t* M, const float* V, const int64_t* voff, const int64_t* list_blocks,
    const int64_t* list_sizes, const int64_t* ids, int64_t w, float* out_d, int64_t* out_i)
{
    if (nprobe > nlist) nprobe = nlist;
    int64_t total_blocks = list_blocks[nlist] > 0 ? list_blocks[nlist] : 1;
    int64_t* blocks = (int64_t*)malloc(sizeof(int64_t) * total_blocks);
    lanemask* valid = (lanemask*)malloc(sizeof(lanemask) * total_blocks);
    float* cd = (float*)malloc(sizeof(float) * ((nlist + LANES - 1) / LANES) * LANES);
    float* pd = (float*)malloc(sizeof(float) * nprobe);
    int64_t* probes = (int64_t*)malloc(sizeof(int64_t) * nprobe);
    if (!blocks || !valid || !cd || !pd || !probes) {
        free(blocks); free(valid); free(cd); free(pd); free(probes);
        return -1;
    }
    for (int64_t r = 0; r < nq; r++) {
        const float* q = Q + r * D;
        /* The nprobe lists of the nearest centroids, ties to the lower list (as l1_topk): centroids
           are offered in index order and enter only when strictly nearer than the worst kept. */
        if (nprobe == nlist) {
            for (int64_t p = 0; p < nprobe; p++) probes[p] = p;
        } else {
            centroid_distances(q, D, PC, nlist, cd);
            heap_init(pd, probes, nprobe);
            for (int64_t c = 0; c < nlist; c++) heap_offer(pd, probes, nprobe, cd[c], c);
        }
        /* The blocks of the probed lists, whatever list they belong to, are summed GROUP at a time. */
        int64_t count = 0, candidates = 0;
        for (int64_t p = 0; p < nprobe; p++) {
            int64_t list = probes[p];
            if (list == NO_INDEX) continue;
            int64_t b0 = list_blocks[list], b1 = list_blocks[list + 1], n = list_sizes[list];
            candidates += n;
            for (int64_t b = b0; b < b1; b++) {
                int64_t left = n - (b - b0) * LANES;
                blocks[count] = b;
                valid[count++] = left >= LANES ? (lanemask)0xFFFF : (lanemask)((1u << left) - 1u);
            }
        }
        /* A heap wider than the candidates would only sort padding (re-searches of tie sets ask
           for widths up to N): keep min(w, candidates) entries, pad the rest. */
        int64_t keep = candidates < w ? candidates : w;
        probe_top t = {out_d + r * w, out_i + r * w, keep, INFINITY, NO_INDEX};
        heap_init(t.hd, t.hi, w);
        int64_t i = 0;
        if (sparse) {
            for (; i + SPARSE_GROUP <= count; i += SPARSE_GROUP)
                scan_group(SPARSE_GROUP, 1, q, D, P, M, V, voff, blocks + i, valid + i, ids, &t);
        } else {
            for (; i + GROUP <= count; i += GROUP)
                scan_group(GROUP, 0, q, D, P, M, V, voff, blocks + i, valid + i, ids, &t);
        }
        if (i + 4 <= count) { scan_group(4, sparse, q, D, P, M, V, voff, blocks + i, valid + i, ids, &t); i += 4; }
        if (i + 2 <= count) { scan_group(2, sparse, q, D, P, M, V, voff, blocks + i, valid + i, ids, &t); i += 2; }
        if (i < count) scan_group(1, sparse, q, D, P, M, V, voff, blocks + i, valid + i, ids, &t);
        heap_finish(t.hd, t.hi, keep);  /* heap -> ascending rows; the padding past keep: */
        for (int64_t j = keep; j < w; j++) t.hi[j] = -1;
    }
    free(blocks); free(valid); free(cd); free(pd); free(probes);
    return 0;
}

/* Top-w rows (see above) of queries Q (nq, D): each probes the nprobe lists of its nearest
   centroids (packed in PC) and scans them, dense (P) or sparse (M, V, voff) keys. */
int64_t lq_ivf_search(const float* Q, int64_t nq, int64_t D, const float* PC, int64_t nlist, int64_t nprobe,
                      int64_t sparse, const float* P, const uint16_t* M, const float* V, const int64_t* voff,
                      const int64_t* list_blocks, const int64_t* list_sizes, const int64_t* ids, int64_t w,
                      float* out_d, int64_t* out_i) {
    if (sparse)
        return ivf_search(1, Q, nq, D, PC, nlist, nprobe, NULL, M, V, voff, list_blocks, list_sizes, ids, w, out_d,
                          out_i);
    return ivf_search(0, Q, nq, D, PC, nlist, nprobe, P, NULL, NULL, NULL, list_blocks, list_sizes, ids, w, out_d,
                      out_i);
}
