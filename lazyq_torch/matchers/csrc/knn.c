/* Exact L1 k-nearest-neighbours (lazyq_torch.matchers.kernels): top-w searches that keep a
   running top-width per query (the (B, N) distance matrix never exists), dense distances, wide
   selections by radix sort, duplicate rows, and the block-column masks of packed keys. The
   distance scans are in knn.h. */
#include "knn.h"

/* Keys of one tile stay in L2 while every query group of a thread scans them. */
#define TILE_BYTES (192 * 1024)

/* The SIMD path compiled: "avx2", "vector" or "scalar" (lazyq_simd.h). */
LQ_DEFINE_SIMD_PATH

/* ------------------------------------------------------------------ top-w state
   Per-slot top-w state: sorted lists for w <= 16, heaps written in place otherwise. */
typedef struct {
    int64_t w;
    float* ld; int32_t* li;      /* sorted lists, SL per slot (w <= 16) */
    float* hd; int64_t* hi;      /* heaps, w per slot (w > 16): the output arrays */
} topw;

static int topw_init(topw* t, int64_t slots, int64_t w, float* out_d, int64_t* out_i) {
    t->w = w; t->hd = out_d; t->hi = out_i; t->ld = NULL; t->li = NULL;
    if (w <= SL) {
        t->ld = (float*)malloc(sizeof(float) * SL * (slots > 0 ? slots : 1));
        t->li = (int32_t*)malloc(sizeof(int32_t) * SL * (slots > 0 ? slots : 1));
        if (!t->ld || !t->li) { free(t->ld); free(t->li); return -1; }
        for (int64_t s = 0; s < slots; s++) sl_init(t->ld + s * SL, t->li + s * SL);
    } else {
        for (int64_t s = 0; s < slots; s++) heap_init(out_d + s * w, out_i + s * w, w);
    }
    return 0;
}

/* Offer (v, index) to slot s; returns the slot's new admission bound. */
static inline float topw_offer(const topw* t, int64_t s, float v, int64_t index) {
    if (t->ld) return sl_offer(t->ld + s * SL, t->li + s * SL, t->w, v, (int32_t)index);
    heap_offer(t->hd + s * t->w, t->hi + s * t->w, t->w, v, index);
    return t->hd[s * t->w];
}

static void topw_finish(topw* t, int64_t slots) {
    for (int64_t s = 0; s < slots; s++) {
        if (t->ld) sl_finish(t->ld + s * SL, t->li + s * SL, t->w, t->hd + s * t->w, t->hi + s * t->w);
        else heap_finish(t->hd + s * t->w, t->hi + s * t->w, t->w);
    }
    free(t->ld); free(t->li);
}

static int64_t tile_blocks(int64_t row_floats) {
    int64_t t = TILE_BYTES / (row_floats * LANES * 4);
    return t < 1 ? 1 : t;
}

/* ------------------------------------------------------------------ block-column masks
   Bit j set when component j of some key of block b is nonzero (D <= 64): cols[b] (a memory's
   constant: LazyKernel computes it once). */
int64_t lq_block_columns(const float* P, int64_t D, int64_t nblocks, uint64_t* cols) {
    for (int64_t b = 0; b < nblocks; b++) {
        const float* kb = P + b * D * LANES;
        uint64_t m = 0;
        for (int64_t j = 0; j < D; j++) {
            uint32_t bits[LANES], any = 0;  /* x != 0 exactly when a bit besides the sign is set */
            memcpy(bits, kb + j * LANES, sizeof bits);
            for (int l = 0; l < LANES; l++) any |= bits[l] & 0x7FFFFFFFu;
            m |= (uint64_t)(any != 0) << j;
        }
        cols[b] = m;
    }
    return 0;
}

/* ------------------------------------------------------------------ top-w searches
   Queries q (G, D) offered to the top-w slots slot[0 .. G) (worst: their admission bounds) over
   blocks [b0, b1). With cols (block-column masks, see above), only the components nonzero in the
   block or in one of the G queries are summed (block_l1_dims_qb: the same sums bit for bit). A
   row whose bound is 0 is final: its w entries are at +0, no distance (a sum of |x| from +0) is
   below, and an equal one has a higher index (keys come in index order; the parts of a split
   search merge canonically); the scan stops once all G rows are. */
static inline __attribute__((always_inline)) void topk_scan(
    int G, const float* q, int64_t D, const float* P, int64_t n, int64_t b0, int64_t b1, const uint64_t* cols,
    const topw* t, const int64_t* slot, float* worst)
{
    vec acc[8];
    float tmp[LANES];
    uint64_t qcols = cols ? query_columns(q, D, G) : 0;
    QUERIES_PREPARE(q, D, G);
    for (int64_t b = b0; b < b1; b++) {
        int final = 0;
        while (final < G && worst[final] == 0.0f) final++;
        if (final == G) return;
        BLOCK_L1(q, D, P + b * D * LANES, G, cols, qcols | cols[b], acc);
        int64_t base = b * LANES;
        lanemask valid = valid_lanes(base, n);
        for (int g = 0; g < G; g++) {
            lanemask m = VLESS(valid, acc[g], worst[g]);
            if (!m) continue;
            VSTORE(tmp, acc[g]);
            float bound = worst[g];
            do {
                int l = __builtin_ctz((unsigned)m);
                m &= m - 1;
                if (tmp[l] < bound) bound = topw_offer(t, slot[g], tmp[l], base + l);
            } while (m);
            worst[g] = bound;
        }
    }
}

/* Block columns of blocks [b0, b1) into cols[b0 .. b1), and 1 when the keys are sparse enough
   for the scans to skip components (at most 3/4 of the block columns nonzero), else 0: the dense
   scan (D <= 64 only). Dense keys are seen in the first chunk of 64 blocks. A matcher calls it
   once per memory (kernels.sparse_columns); lq_l1_topk in every call. */
int64_t lq_sparse_columns(const float* P, int64_t D, int64_t b0, int64_t b1, uint64_t* cols) {
    if (D > 64 || b1 <= b0) return 0;
    int64_t nonzero = 0;
    for (int64_t c0 = b0; c0 < b1; c0 += 64) {
        int64_t c1 = c0 + 64 < b1 ? c0 + 64 : b1;
        lq_block_columns(P + c0 * D * LANES, D, c1 - c0, cols + c0);
        for (int64_t b = c0; b < c1; b++) nonzero += __builtin_popcountll(cols[b]);
        if (4 * nonzero > 3 * D * (c1 - b0)) return 0;
    }
    return 1;
}

/* lq_sparse_columns in a buffer of its own (indexed by block, b1 long), or NULL for the dense
   scan. The caller frees it. */
static uint64_t* sparse_columns(const float* P, int64_t D, int64_t b0, int64_t b1) {
    if (D > 64 || b1 <= b0) return NULL;
    uint64_t* cols = (uint64_t*)malloc(sizeof(uint64_t) * (size_t)b1);
    if (!cols) return NULL;  /* the dense scan needs none */
    if (!lq_sparse_columns(P, D, b0, b1, cols)) { free(cols); return NULL; }
    return cols;
}

/* ------------------------------------------------------------------ the min filter
   |k - q| = k + q - 2 min(k, q), so a key's distance is S(k) + S(q) - 2 sum_j min(k_j, q_j)
   (S: the sum of the components): one min and one add per part of terms instead of the exact
   scan's sub, abs and add. The sum is PMUL_ADD(min, 1, acc) (= acc + min, one rounding), with
   FMA an fma: Zen 3 runs min and add on the same two pipes, the fma on the other two, so 2
   operations on 4 pipes per 8 terms instead of 3. Those sums are not the exact distances
   (another order, another rounding), so they only filter: per query, every key whose
   approximate distance A = S(k) - 2 M (S(q) dropped: the same for every key of a query; 2 M is
   exact) could be among the w nearest by exact distance is kept, then the kept keys' exact
   distances (the fixed-order sum, knn.h) are offered to the top-w lists in index order: the
   same results bit for bit.

   The margin. With u = 2^-24, g = D u / (1 - D u) (gamma_D), L1(x) = sum |x_j|, E the real
   distance of a key, R its exact (fixed-order float) distance and E' = E - S(q):
     |A - E'| <= g (3 L1(k) + 2 L1(q)) =: dA   (S(k): g_{D-1} L1(k); M: g_{D-1} (L1(k) + L1(q)),
                                                |min(a, b)| <= |a| + |b|, twice; the one
                                                rounding of S(k) - 2 M, |S(k) - 2 M| <= 3 L1(k) +
                                                2 L1(q) up to g: its u folds into g_D);
     |R - E| <= g E <= g (L1(k) + L1(q)) =: dR  (D roundings of nonnegative terms).
   If key i is among the exact top w (by (R, index)) but not among the w smallest A, one of
   those w, j, comes after i: R_j >= R_i, so A_i <= E'_i + dA <= E'_j + 2 dR + dA <= A_j + 2 dA +
   2 dR: A_i <= (w-th smallest A) + 2 (dA + dR) <= tau + g (8 L1max + 6 L1(q)), tau the running
   w-th smallest A (never below the final one), L1max the largest L1(k) of the call. The margin
   taken is twice that with g_{D+2} (covering the float sums of the L1s and the double
   arithmetic), and the threshold tau + margin is rounded up to a float. Additions and
   subtractions are exact when their result is subnormal, so the bounds hold at any scale down
   to zero; up: the filter is used only when every L1 is at most FILTER_LIMIT (no sum can
   overflow) and finite (no NaN or inf: else the exact scan, for the whole call (keys) or the
   row (a query)). A row whose kept keys overflow FILTER_CAP (many keys within the margin of
   each other: ties, discrete data) at block b is searched exactly from b on, after its kept keys
   before b (the same argument on the keys seen so far; with w of them at distance 0 the scan
   stops at once: topk_scan); when most rows of a chunk fell back after a tile, all do. */
#define FILTER_G (NPARTS <= 2 ? 5 : 2)  /* queries per group: 10 (AVX2) or 8 accumulators, the key parts, a query */
#define FILTER_CAP 64       /* kept keys per row before it falls back to the exact scan */
#define FILTER_MIN_QUERIES 16  /* below this the per-call key sums are not repaid */
#define FILTER_LIMIT 0x1p100f
#define FILTER_ROWS 320    /* rows searched together (their state: 200 kB) */

typedef struct {
    int64_t w;
    float* thr;              /* per row: the admission threshold (-inf: the row is searched exactly) */
    float* margin;           /* per row */
    float* smallest;         /* per row: the w smallest A seen, ascending (+inf past them), SL apart */
    float* kept_a; int32_t* kept_i; int32_t* count;  /* per row: up to FILTER_CAP kept keys (A, index), in index order */
    int64_t* resume;         /* per row: -1, or the block from which the row is searched exactly */
} l1_filter;

static inline float float_up(double x) {  /* the least float >= x */
    float f = (float)x;
    if ((double)f < x) f = nextafterf(f, INFINITY);
    return f;
}

/* Keep only the row's kept keys at most its threshold; returns how many are left. */
static int32_t filter_compact(l1_filter* f, int64_t r) {
    float* a = f->kept_a + r * FILTER_CAP;
    int32_t* ix = f->kept_i + r * FILTER_CAP;
    float thr = f->thr[r];
    int32_t m = 0;
    for (int32_t j = 0; j < f->count[r]; j++) {
        a[m] = a[j]; ix[m] = ix[j];
        m += a[j] <= thr;
    }
    f->count[r] = m;
    return m;
}

/* Keep the lanes m of a block (A in v, keys base..) that are at most the row's threshold; each
   below the w-th smallest A seen enters the sorted w smallest, and the threshold follows it. */
static void filter_hits(l1_filter* f, int64_t r, const float* v, int64_t base, lanemask m) {
    float* a = f->kept_a + r * FILTER_CAP;
    int32_t* ix = f->kept_i + r * FILTER_CAP;
    float* sm = f->smallest + r * SL;
    int32_t count = f->count[r];
    float thr = f->thr[r], margin = f->margin[r], tau = sm[f->w - 1];
    if (thr == -INFINITY) return;  /* a row searched exactly (its A are never -inf: not worth the doubt) */
    do {
        int l = __builtin_ctz((unsigned)m);
        m &= m - 1;
        float x = v[l];
        if (!(x <= thr)) continue;
        if (count == FILTER_CAP) {
            f->count[r] = count;
            /* too many keys within the margin of the w-th (ties): the row is searched exactly from
               this block on, its kept keys of the blocks before it summed exactly */
            if (filter_compact(f, r) > FILTER_CAP - LANES) { f->thr[r] = -INFINITY; f->resume[r] = base / LANES; return; }
            count = f->count[r];
        }
        a[count] = x; ix[count] = (int32_t)(base + l);
        count++;
        if (x < tau) {
            int64_t j = f->w - 1;
            for (; j > 0 && sm[j - 1] > x; j--) sm[j] = sm[j - 1];
            sm[j] = x;
            tau = sm[f->w - 1];
            thr = tau + margin;
            f->thr[r] = thr;
        }
    } while (m);
    f->count[r] = count;
}

/* A of G queries (q: their rows, D apart) to the keys of blocks [t0, t1), offered to rows r0..
   of f. Sk: S(k) of every key from block 0 of the call (sb0). Each query component is broadcast
   from q by its load (no broadcast copy of the queries: less to keep in L1). */
static inline __attribute__((always_inline)) void filter_scan(
    int G, const float* q, int64_t D, const float* P, int64_t n, const float* Sk, int64_t sb0, int64_t t0,
    int64_t t1, l1_filter* f, int64_t r0)
{
    float a[5 * LANES];
    for (int64_t b = t0; b < t1; b++) {
        const float* kb = P + b * D * LANES;
        part m[5][NPARTS], k[NPARTS], one = PSET1(1.0f), minus2 = PSET1(-2.0f);
        for (int g = 0; g < G; g++) for (int p = 0; p < NPARTS; p++) m[g][p] = PZERO();
#pragma GCC unroll 2
        for (int64_t j = 0; j < D; j++) {
            for (int p = 0; p < NPARTS; p++) k[p] = PLOAD(kb + j * LANES + p * PART_LANES);
#pragma GCC unroll 8
            for (int g = 0; g < G; g++) {
                part qv = PSET1(q[g * D + j]);
                PKEEP(qv);  /* one load of the component for every part, not one folded into each min */
                for (int p = 0; p < NPARTS; p++) m[g][p] = PMUL_ADD(PMIN(k[p], qv), one, m[g][p]);
            }
        }
        /* A, and whether any lane is at most its row's threshold (their least lane per row): few
           blocks have one, so the lanes are only looked at then (no call while the sums are in
           registers) */
        const float* s = Sk + (b - sb0) * LANES;
        part A[5][NPARTS];
        pmask any = PLE(PSET1(1.0f), PZERO());
        for (int g = 0; g < G; g++) {
            for (int p = 0; p < NPARTS; p++) A[g][p] = PMUL_ADD(m[g][p], minus2, PLOAD(s + p * PART_LANES));
            part lo = A[g][0];
            for (int p = 1; p < NPARTS; p++) lo = PMIN(lo, A[g][p]);
            any = POR(any, PLE(lo, PSET1(f->thr[r0 + g])));
        }
        if (!PANY(any)) continue;
        int64_t base = b * LANES;
        lanemask valid = valid_lanes(base, n), hits[5];
        for (int g = 0; g < G; g++) {
            hits[g] = 0;
            for (int p = 0; p < NPARTS; p++) {
                hits[g] |= PBITS(PLE(A[g][p], PSET1(f->thr[r0 + g]))) << (p * PART_LANES);
                PSTORE(a + g * LANES + p * PART_LANES, A[g][p]);
            }
            hits[g] &= valid;
        }
        for (int g = 0; g < G; g++) if (hits[g]) filter_hits(f, r0 + g, a + g * LANES, base, hits[g]);
    }
}

/* The exact distances of query q to keys ix[0 .. m) (m <= 8), in the fixed order of knn.h's
   scans (the same bits): the components of the m keys in turn, so that their loads (a cache
   line each, far apart) are in flight together. */
static inline void exact_l1(const float* q, int64_t D, const float* P, const int32_t* ix, int m, float* out) {
    const float* k[8];
    float acc[8];
    for (int c = 0; c < m; c++) { k[c] = P + (ix[c] / LANES) * D * LANES + ix[c] % LANES; acc[c] = 0.0f; }
    for (int64_t j = 0; j < D; j++)
        for (int c = 0; c < m; c++) acc[c] = acc[c] + fabsf(k[c][j * LANES] - q[j]);
    for (int c = 0; c < m; c++) out[c] = acc[c];
}

/* When most of the rows (rows of f) fell back (ties), the others too, from block resume on (the
   filter would only cost); returns whether it gave up. */
static __attribute__((noinline)) int filter_give_up(l1_filter* f, int64_t rows, int64_t resume) {
    int64_t fell = 0;
    for (int64_t r = 0; r < rows; r++) fell += f->resume[r] >= 0;
    if (2 * fell <= rows) return 0;
    for (int64_t r = 0; r < rows; r++)
        if (f->resume[r] < 0) { f->resume[r] = resume; f->thr[r] = -INFINITY; }
    return 1;
}

/* Row r of f (query q, row s of t) into t: the kept keys' exact distances, in index order; a
   row that fell back at block b: its kept keys before b (a superset of its w nearest there: each
   was at most every threshold of the row until then), then the exact scan from b. */
static __attribute__((noinline)) void filter_finish(l1_filter* f, int64_t r, const float* q, int64_t D,
                                                    const float* P, int64_t n, int64_t b1, topw* t, int64_t s) {
    int64_t resume = f->resume[r];
    if (resume < 0) filter_compact(f, r);
    int32_t count = f->count[r];
    const int32_t* ix = f->kept_i + r * FILTER_CAP;
    if (resume >= 0) while (count > 0 && ix[count - 1] >= resume * LANES) count--;
    float bound = INFINITY, d[8];
    for (int32_t k0 = 0; k0 < count; k0 += 8) {
        int m = count - k0 < 8 ? (int)(count - k0) : 8;
        exact_l1(q, D, P, ix + k0, m, d);
        for (int k = 0; k < m; k++) if (d[k] < bound) bound = topw_offer(t, s, d[k], ix[k0 + k]);
    }
    if (resume >= 0 && resume < b1) topk_scan(1, q, D, P, n, resume, b1, NULL, t, &s, &bound);
}

/* lq_l1_topk_cols's dense search (cols NULL, w <= SL) through the filter into t; returns 1
   when done, 0 when the filter does not apply (keys not all finite and below FILTER_LIMIT), -1
   out of memory. */
static int64_t filter_topk(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n, int64_t b0,
                           int64_t b1, int64_t w, topw* t) {
    int64_t nb = b1 - b0;
    float* Sk = (float*)malloc(sizeof(float) * LANES * nb);
    if (!Sk) return -1;
    /* S(k) and L1(k) of every key; the largest L1 */
    float l1max = 0.0f, l1[LANES];
    for (int64_t b = b0; b < b1; b++) {
        const float* kb = P + b * D * LANES;
        vec sk = VZERO(), lk = VZERO();
        for (int64_t j = 0; j < D; j++) {
            vec kv = VLOAD(kb + j * LANES);
            sk = VADD(sk, kv); lk = VADD(lk, VABSDIFF(kv, VZERO()));
        }
        lanemask valid = valid_lanes(b * LANES, n);
        if (VLESS_EQ(valid, lk, FILTER_LIMIT) != valid) { free(Sk); return 0; }
        VSTORE(l1, lk);
        for (int l = 0; l < LANES; l++) if (valid >> l & 1) l1max = l1[l] > l1max ? l1[l] : l1max;
        VSTORE(Sk + (b - b0) * LANES, sk);
    }

    l1_filter f;
    int64_t rows = nq < FILTER_ROWS ? nq : FILTER_ROWS;
    f.w = w;
    f.thr = (float*)malloc(sizeof(float) * rows); f.margin = (float*)malloc(sizeof(float) * rows);
    f.kept_a = (float*)malloc(sizeof(float) * FILTER_CAP * rows); f.kept_i = (int32_t*)malloc(sizeof(int32_t) * FILTER_CAP * rows);
    f.count = (int32_t*)malloc(sizeof(int32_t) * rows); f.smallest = (float*)malloc(sizeof(float) * SL * rows);
    f.resume = (int64_t*)malloc(sizeof(int64_t) * rows);
    int64_t status = 1;
    if (!f.thr || !f.margin || !f.kept_a || !f.kept_i || !f.count || !f.smallest || !f.resume) { status = -1; goto done; }
    const double u = 0x1p-24, g = (double)(D + 2) * u / (1.0 - (double)(D + 2) * u);
    int64_t tile = tile_blocks(D);
    for (int64_t c0 = 0; c0 < nq; c0 += rows) {  /* rows c0 .. c1 of Q, rows 0 .. c1 - c0 of f */
        int64_t c1 = c0 + rows < nq ? c0 + rows : nq;
        for (int64_t r = 0; r < c1 - c0; r++) {
            const float* q = Q + (c0 + r) * D;
            float l1q = 0.0f;
            for (int64_t j = 0; j < D; j++) l1q = l1q + fabsf(q[j]);
            /* the margin above, and what the float sum threshold = tau + margin may round off
               (|tau| <= 2 (3 L1max + 2 L1(q))) */
            double margin = 2.0 * g * (8.0 * (double)l1max + 6.0 * (double)l1q);
            f.margin[r] = float_up(margin + 4.0 * u * (3.0 * (double)l1max + 2.0 * (double)l1q + margin));
            f.count[r] = 0;
            for (int j = 0; j < SL; j++) f.smallest[r * SL + j] = INFINITY;
            int fine = l1q <= FILTER_LIMIT;  /* else a NaN, inf or huge query: exact */
            f.thr[r] = fine ? INFINITY : -INFINITY;
            f.resume[r] = fine ? -1 : b0;
        }
        for (int64_t t0 = b0; t0 < b1; t0 += tile) {
            int64_t t1 = t0 + tile < b1 ? t0 + tile : b1;
            for (int64_t r = 0; r < c1 - c0; r += FILTER_G) {
                int G = c1 - c0 - r < FILTER_G ? (int)(c1 - c0 - r) : FILTER_G;
                const float* q = Q + (c0 + r) * D;
                switch (G) {
                    case 5: filter_scan(5, q, D, P, n, Sk, b0, t0, t1, &f, r); break;
                    case 4: filter_scan(4, q, D, P, n, Sk, b0, t0, t1, &f, r); break;
                    case 3: filter_scan(3, q, D, P, n, Sk, b0, t0, t1, &f, r); break;
                    case 2: filter_scan(2, q, D, P, n, Sk, b0, t0, t1, &f, r); break;
                    default: filter_scan(1, q, D, P, n, Sk, b0, t0, t1, &f, r); break;
                }
            }
            if (t1 < b1 && filter_give_up(&f, c1 - c0, t1)) break;
        }
        for (int64_t r = 0; r < c1 - c0; r++) filter_finish(&f, r, Q + (c0 + r) * D, D, P, n, b1, t, c0 + r);
    }
done:
    free(Sk); free(f.thr); free(f.margin); free(f.kept_a); free(f.kept_i); free(f.count); free(f.smallest); free(f.resume);
    return status;
}

/* Rows in lq_l1_topk_cols's order: by their nonzero components (the first 64), then index. */
typedef struct { uint64_t cols; int64_t row; } query_key;

static int query_key_cmp(const void* x, const void* y) {
    const query_key *a = (const query_key*)x, *b = (const query_key*)y;
    return a->cols != b->cols ? (a->cols > b->cols) - (a->cols < b->cols) : (a->row > b->row) - (a->row < b->row);
}

/* lq_l1_topk with the block columns given (cols[b] for every block b, e.g. lq_block_columns of
   the whole memory, computed once), or NULL for the dense scan: the same results either way. */
int64_t lq_l1_topk_cols(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n,
                        int64_t b0, int64_t b1, int64_t w, const uint64_t* cols, float* out_d, int64_t* out_i) {
    /* per row of the exact scan: its key, slot and bound, and the rows in that order (Qs) */
    int64_t rows = nq > 0 ? nq : 1, done = 0, tile = tile_blocks(D);
    char* work = (char*)malloc((size_t)rows * (sizeof(query_key) + sizeof(int64_t) + sizeof(float) * (D + 1)));
    topw t;
    if (!work || topw_init(&t, nq, w, out_d, out_i)) { free(work); return -1; }
    query_key* order = (query_key*)work; int64_t* slot = (int64_t*)(order + rows);
    float *worst = (float*)(slot + rows), *Qs = worst + rows;
    if (!cols && w <= SL && D >= 1 && D <= QB_MAX_D && nq >= FILTER_MIN_QUERIES && b1 > b0)
        done = filter_topk(Q, nq, D, P, n, b0, b1, w, &t);
    /* else the exact scan, its rows grouped by their nonzero components (a row's sums and offers
       do not depend on its group): rows alike share a group (fewer components to sum), and the
       queries at distance 0 from w keys (a memory's zero situations) fill groups that stop early */
    for (int64_t r = 0; r < nq && !done; r++)
        order[r] = (query_key){ query_columns(Q + r * D, D < 64 ? D : 64, 1), r };
    if (!done) qsort(order, (size_t)nq, sizeof(query_key), query_key_cmp);
    for (int64_t r = 0; r < nq && !done; r++) {
        slot[r] = order[r].row; worst[r] = INFINITY;
        memcpy(Qs + r * D, Q + slot[r] * D, sizeof(float) * D);
    }
    for (int64_t t0 = b0; t0 < b1 && !done; t0 += tile) {
        int64_t t1 = t0 + tile < b1 ? t0 + tile : b1, r = 0;
        for (; r + 8 <= nq; r += 8) topk_scan(8, Qs + r * D, D, P, n, t0, t1, cols, &t, slot + r, worst + r);
        for (; r + 4 <= nq; r += 4) topk_scan(4, Qs + r * D, D, P, n, t0, t1, cols, &t, slot + r, worst + r);
        for (; r < nq; r++) topk_scan(1, Qs + r * D, D, P, n, t0, t1, cols, &t, slot + r, worst + r);
    }
    topw_finish(&t, nq);
    free(work);
    return done < 0 ? -1 : 0;
}

/* Exact top-w by (distance, index) of queries Q (nq, D) over key blocks [b0, b1) of P (n keys).
   out_d, out_i: (nq, w) ascending, padded with (+inf, -1). The block columns are found here
   (sparse_columns); a caller that searches one memory many times passes them once computed
   (lq_l1_topk_cols). */
int64_t lq_l1_topk(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n,
                   int64_t b0, int64_t b1, int64_t w, float* out_d, int64_t* out_i) {
    uint64_t* cols = sparse_columns(P, D, b0, b1);
    int64_t status = lq_l1_topk_cols(Q, nq, D, P, n, b0, b1, w, cols, out_d, out_i);
    free(cols);
    return status;
}

/* ------------------------------------------------------------------ tie flags
   Of top-w rows D (nq, w) ascending, for the first k <= w columns: flags[r] = 2 when the k-th
   distance is finite and equal to the (k+1)-th (the row needs more candidates), | 1 when two
   neighbouring finite distances among the first k are equal (the row's order needs its tie
   keys); 0 for a row whose first k are final. Returns the number of rows flagged. The same
   tests as ties.search_with_ties's torch expressions. */
int64_t lq_tie_flags(const float* D, int64_t nq, int64_t w, int64_t k, uint8_t* flags) {
    int64_t flagged = 0;
    for (int64_t r = 0; r < nq; r++) {
        const float* d = D + r * w;
        uint8_t f = 0;
        if (w > k && d[k] == d[k - 1] && isfinite(d[k - 1])) f |= 2;
        for (int64_t j = 1; j < k; j++)
            if (d[j] == d[j - 1] && isfinite(d[j])) { f |= 1; break; }
        flags[r] = f;
        flagged += f != 0;
    }
    return flagged;
}

/* ------------------------------------------------------------------ dense distances */
/* Every distance: out (nq, n). */
int64_t lq_l1_dense(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n, float* out) {
    int64_t nblocks = (n + LANES - 1) / LANES, tile = tile_blocks(D);
    for (int64_t t0 = 0; t0 < nblocks; t0 += tile) {
        int64_t t1 = t0 + tile < nblocks ? t0 + tile : nblocks;
        int64_t r = 0;
        for (; r + 8 <= nq; r += 8) dense_scan(8, Q + r * D, D, P, n, t0, t1, NULL, out + r * n);
        for (; r < nq; r++) dense_scan(1, Q + r * D, D, P, n, t0, t1, NULL, out + r * n);
    }
    return 0;
}

/* ------------------------------------------------------------------ wide selections
   For widths that are a large share of N (re-searches of big tie sets): each row's distances
   are computed densely (in index order) and sorted by a stable LSD radix sort on their bit
   patterns (distances are >= +0, so the bits sort like the values): the canonical
   (distance, index) order, whatever the number of equal distances. */
static int64_t radix_sort(uint32_t* keys, int32_t* index, uint32_t* keys2, int32_t* index2, int64_t n) {
    /* Returns 0 if the result is in (keys, index), 1 if in (keys2, index2). */
    int64_t count[256];
    int where = 0;
    for (int shift = 0; shift < 32; shift += 8) {
        uint32_t* src_k = where ? keys2 : keys; int32_t* src_i = where ? index2 : index;
        uint32_t* dst_k = where ? keys : keys2; int32_t* dst_i = where ? index : index2;
        memset(count, 0, sizeof count);
        for (int64_t i = 0; i < n; i++) count[(src_k[i] >> shift) & 255u]++;
        int skip = 0;
        for (int b = 0; b < 256; b++) if (count[b] == n) { skip = 1; break; }
        if (skip) continue;  /* every key has this byte: the pass would not move anything */
        int64_t total = 0;
        for (int b = 0; b < 256; b++) { int64_t c = count[b]; count[b] = total; total += c; }
        for (int64_t i = 0; i < n; i++) {
            int64_t pos = count[(src_k[i] >> shift) & 255u]++;
            dst_k[pos] = src_k[i]; dst_i[pos] = src_i[i];
        }
        where ^= 1;
    }
    return where;
}

int64_t lq_l1_select(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n, int64_t w,
                     float* out_d, int64_t* out_i) {
    int64_t nblocks = (n + LANES - 1) / LANES, keep = w < n ? w : n, m = n > 0 ? n : 1;
    float* rows = (float*)malloc(sizeof(float) * 8 * m);
    uint32_t* keys = (uint32_t*)malloc(sizeof(uint32_t) * 2 * m);
    int32_t* index = (int32_t*)malloc(sizeof(int32_t) * 2 * m);
    if (!rows || !keys || !index) { free(rows); free(keys); free(index); return -1; }
    for (int64_t r0 = 0; r0 < nq; r0 += 8) {
        int64_t g_count = nq - r0 < 8 ? nq - r0 : 8;
        if (g_count == 8) dense_scan(8, Q + r0 * D, D, P, n, 0, nblocks, NULL, rows);
        else for (int64_t g = 0; g < g_count; g++) dense_scan(1, Q + (r0 + g) * D, D, P, n, 0, nblocks, NULL, rows + g * n);
        for (int64_t g = 0; g < g_count; g++) {
            memcpy(keys, rows + g * n, sizeof(uint32_t) * n);
            for (int64_t i = 0; i < n; i++) index[i] = (int32_t)i;
            int64_t where = radix_sort(keys, index, keys + m, index + m, n);
            const uint32_t* sorted_k = keys + where * m; const int32_t* sorted_i = index + where * m;
            float* d = out_d + (r0 + g) * w; int64_t* ix = out_i + (r0 + g) * w;
            memcpy(d, sorted_k, sizeof(float) * keep);
            for (int64_t j = 0; j < keep; j++) ix[j] = sorted_i[j];
            for (int64_t j = keep; j < w; j++) { d[j] = INFINITY; ix[j] = -1; }
        }
    }
    free(rows); free(keys); free(index);
    return 0;
}

/* ------------------------------------------------------------------ duplicate rows
   Identical queries have identical raw results: search each distinct row once. inverse[i] =
   the distinct row of row i, in order of first occurrence; returns the number of distinct rows
   (first[j] = the first row of distinct row j). Rows are compared bit for bit. */
static inline uint64_t row_hash(const uint32_t* row, int64_t d) {
    uint64_t h = 0x9E3779B97F4A7C15ull;
    for (int64_t j = 0; j < d; j++) { h ^= row[j]; h *= 0xBF58476D1CE4E5B9ull; h ^= h >> 29; }
    return h;
}

int64_t lq_unique_rows(const float* X, int64_t n, int64_t d, int64_t* inverse, int64_t* first) {
    int64_t size = 16;
    while (size < 2 * n) size <<= 1;
    int64_t* table = (int64_t*)malloc(sizeof(int64_t) * size);
    if (!table) return -1;
    for (int64_t s = 0; s < size; s++) table[s] = -1;
    const uint32_t* bits = (const uint32_t*)X;
    int64_t n_unique = 0;
    for (int64_t i = 0; i < n; i++) {
        const uint32_t* row = bits + i * d;
        int64_t slot = (int64_t)(row_hash(row, d) & (uint64_t)(size - 1));
        for (;;) {
            int64_t u = table[slot];
            if (u < 0) { table[slot] = n_unique; first[n_unique] = i; inverse[i] = n_unique++; break; }
            if (memcmp(bits + first[u] * d, row, sizeof(uint32_t) * d) == 0) { inverse[i] = u; break; }
            slot = (slot + 1) & (size - 1);
        }
    }
    free(table);
    return n_unique;
}

/* torch.unique(rows, dim=0, return_inverse=True) on CPU compares rows one tensor op at a time:
   this gives the same result (distinct rows sorted lexicographically by value, -0 == +0, and
   the inverse map) by hashing, then a merge sort of the distinct rows only. */
static inline int row_cmp(const float* a, const float* b, int64_t d) {
    for (int64_t j = 0; j < d; j++) {
        if (a[j] < b[j]) return -1;
        if (a[j] > b[j]) return 1;
    }
    return 0;
}

static inline uint64_t value_hash(const float* row, int64_t d) {
    uint64_t h = 0x9E3779B97F4A7C15ull;
    for (int64_t j = 0; j < d; j++) {
        uint32_t bits; float v = row[j] + 0.0f;  /* -0 + 0 = +0: equal values, equal bits */
        memcpy(&bits, &v, 4);
        h ^= bits; h *= 0xBF58476D1CE4E5B9ull; h ^= h >> 29;
    }
    return h;
}

int64_t lq_unique_rows_sorted(const float* X, int64_t n, int64_t d, int64_t* inverse, int64_t* first) {
    int64_t size = 16;
    while (size < 2 * n) size <<= 1;
    int64_t* table = (int64_t*)malloc(sizeof(int64_t) * size);
    int64_t* order = (int64_t*)malloc(sizeof(int64_t) * (n > 0 ? n : 1));
    int64_t* spare = (int64_t*)malloc(sizeof(int64_t) * (n > 0 ? n : 1));
    if (!table || !order || !spare) { free(table); free(order); free(spare); return -1; }
    for (int64_t s = 0; s < size; s++) table[s] = -1;
    int64_t n_unique = 0;
    for (int64_t i = 0; i < n; i++) {
        const float* row = X + i * d;
        int64_t slot = (int64_t)(value_hash(row, d) & (uint64_t)(size - 1));
        for (;;) {
            int64_t u = table[slot];
            if (u < 0) { table[slot] = n_unique; first[n_unique] = i; inverse[i] = n_unique++; break; }
            if (row_cmp(X + first[u] * d, row, d) == 0) { inverse[i] = u; break; }
            slot = (slot + 1) & (size - 1);
        }
    }
    /* bottom-up merge sort of the distinct ids by their rows */
    for (int64_t u = 0; u < n_unique; u++) order[u] = u;
    for (int64_t width = 1; width < n_unique; width *= 2) {
        for (int64_t lo = 0; lo < n_unique; lo += 2 * width) {
            int64_t mid = lo + width < n_unique ? lo + width : n_unique;
            int64_t hi = lo + 2 * width < n_unique ? lo + 2 * width : n_unique;
            int64_t a = lo, b = mid, o = lo;
            while (a < mid && b < hi)
                spare[o++] = row_cmp(X + first[order[b]] * d, X + first[order[a]] * d, d) < 0 ? order[b++] : order[a++];
            while (a < mid) spare[o++] = order[a++];
            while (b < hi) spare[o++] = order[b++];
        }
        int64_t* t = order; order = spare; spare = t;
    }
    /* rank of each distinct id; first[] in sorted order */
    for (int64_t r = 0; r < n_unique; r++) { table[order[r]] = r; spare[r] = first[order[r]]; }
    for (int64_t r = 0; r < n_unique; r++) first[r] = spare[r];
    for (int64_t i = 0; i < n; i++) inverse[i] = table[inverse[i]];
    free(table); free(order); free(spare);
    return n_unique;
}

/* ------------------------------------------------------------------ tie selection from distances
   Rows of a distance matrix Dm (nq, n): row r's first w entries by (distance, key, index)
   ("random": keys of row number rows[r] under the call's seeds sa, sb) or by
   (distance, index), into out_d / out_i (nq, w), padded with +inf / -1 past n: what
   ties.search_with_ties returns for a backend with these distances. Per row: the wn = min(w, n)
   smallest distances by a sorted insertion list (small wn; blocks of 16 with nothing below its
   last skipped by one vector compare) or a selection, the entries at most
   the wn-th (all below it enter; of the tied, the smallest keys), then the wn ordered. */
static float nth_float(float* a, int64_t n, int64_t k) {  /* the k-th smallest (0-based); a is permuted */
    int64_t lo = 0, hi = n - 1;
    while (lo < hi) {
        float x = a[lo + (hi - lo) / 2];
        int64_t i = lo, j = hi;
        while (i <= j) {
            while (a[i] < x) i++;
            while (a[j] > x) j--;
            if (i <= j) { float t = a[i]; a[i] = a[j]; a[j] = t; i++; j--; }
        }
        if (k <= j) hi = j; else if (k >= i) lo = i; else return a[k];
    }
    return a[k];
}

static int tentry_cmp(const void* x, const void* y) {
    tentry a = *(const tentry*)x, b = *(const tentry*)y;
    return tentry_lt(a, b) ? -1 : (tentry_lt(b, a) ? 1 : 0);
}

static int tied_cmp(const void* x, const void* y) {  /* (key, index) */
    const tentry* a = (const tentry*)x; const tentry* b = (const tentry*)y;
    if (a->key != b->key) return a->key < b->key ? -1 : 1;
    return a->i < b->i ? -1 : (a->i > b->i ? 1 : 0);
}

/* Row d (n distances) -> its first w entries by the tie rule t into od / oi, padded past n.
   Buffers: scratch (n floats), sel (n entries), tied_at (n indices). */
static void select_row(const float* d, int64_t n, int64_t w, int random, tie_row t, float* scratch, tentry* sel,
                       int64_t* tied_at, float* od, int64_t* oi) {
    int64_t wn = w < n ? w : n;
    for (int64_t j = wn; j < w; j++) { od[j] = INFINITY; oi[j] = -1; }
    if (wn == 0) return;
    float kth;
    if (wn <= 32) {  /* a sorted list of the wn smallest values */
        float top[32];
        int64_t m = 0, i = 0;
        for (; m < wn; i++) {  /* the first wn values */
            float x = d[i];
            int64_t j = m++;
            while (j > 0 && x < top[j - 1]) { top[j] = top[j - 1]; j--; }
            top[j] = x;
        }
        for (; i < n; i += LANES) {
            int64_t stop = i + LANES < n ? i + LANES : n;
            lanemask hit = stop - i == LANES ? VLESS((lanemask)0xFFFF, VLOAD(d + i), top[wn - 1]) : 1;
            if (!hit) continue;
            for (int64_t q = i; q < stop; q++) {
                float x = d[q];
                if (!(x < top[wn - 1])) continue;
                int64_t j = wn - 1;
                while (j > 0 && x < top[j - 1]) { top[j] = top[j - 1]; j--; }
                top[j] = x;
            }
        }
        kth = top[wn - 1];
    } else {
        memcpy(scratch, d, sizeof(float) * n);
        kth = nth_float(scratch, n, wn - 1);
    }
    /* the entries below kth (near, at most wn - 1 of them) into sel, the tied after them
       (their indices gathered in tied_at first); blocks of 16 above kth skipped */
    int64_t near = 0, T = 0;
    for (int64_t i = 0; i < n; i += LANES) {
        int64_t stop = i + LANES < n ? i + LANES : n;
        lanemask hit = stop - i == LANES ? VLESS_EQ((lanemask)0xFFFF, VLOAD(d + i), kth) : 1;
        if (!hit) continue;
        for (int64_t q = i; q < stop; q++) {
            if (d[q] < kth) { tentry e = { d[q], q, 0 }; sel[near++] = e; }
            else if (d[q] == kth) tied_at[T++] = q;
        }
    }
    int64_t m = near + T;
    for (int64_t j = 0; j < T; j++) {
        int64_t q = tied_at[j];
        tentry e = { kth, q, random ? tie_key(t, q) : 0 };
        sel[near + j] = e;
    }
    if (m > wn) {  /* the wn - near tied entries of smallest (key, index) */
        tentry* tied = sel + near;
        int64_t need = wn - near;
        if (T > 4 * need + 16) {  /* partial: keep the need smallest by selection */
            int64_t lo = 0, hi = T - 1, k = need - 1;
            while (lo < hi) {
                tentry x = tied[lo + (hi - lo) / 2];
                int64_t i = lo, j = hi;
                while (i <= j) {
                    while (tied_cmp(&tied[i], &x) < 0) i++;
                    while (tied_cmp(&tied[j], &x) > 0) j--;
                    if (i <= j) { tentry s = tied[i]; tied[i] = tied[j]; tied[j] = s; i++; j--; }
                }
                if (k <= j) hi = j; else if (k >= i) lo = i; else break;
            }
        } else {
            qsort(tied, (size_t)T, sizeof(tentry), tied_cmp);
        }
    }
    if (random) for (int64_t j = 0; j < near; j++) sel[j].key = tie_key(t, sel[j].i);
    qsort(sel, (size_t)wn, sizeof(tentry), tentry_cmp);
    for (int64_t j = 0; j < wn; j++) { od[j] = sel[j].d; oi[j] = sel[j].i; }
}

int64_t lq_select_ties(const float* Dm, int64_t nq, int64_t n, int64_t w, int64_t random, uint32_t sa, uint32_t sb,
                       const int64_t* rows, float* out_d, int64_t* out_i) {
    uint32_t ha = seed_state(sa), hb = seed_state(sb);
    float* scratch = (float*)malloc(sizeof(float) * (n > 0 ? n : 1));
    tentry* sel = (tentry*)malloc(sizeof(tentry) * (n > 0 ? n : 1));
    int64_t* tied_at = (int64_t*)malloc(sizeof(int64_t) * (n > 0 ? n : 1));
    if (!scratch || !sel || !tied_at) { free(scratch); free(sel); free(tied_at); return -1; }
    for (int64_t r = 0; r < nq; r++)
        select_row(Dm + r * n, n, w, (int)random, tie_row_of((int)random, ha, hb, (uint64_t)rows[r]), scratch, sel,
                   tied_at, out_d + r * w, out_i + r * w);
    free(scratch); free(sel); free(tied_at);
    return 0;
}

/* ------------------------------------------------------------------ a whole small search
   Matcher.search of nq queries in one call, for a width k with k + 1 <= SL: the top k + 1 of
   lq_l1_topk_cols (cols may be NULL), and each row whose k + 1 show a tie (lq_tie_flags' tests)
   again from its dense distances (lq_l1_dense: the same sums) by the tie rule (select_row);
   rows: the rows' numbers in the call (NULL: 0 .. nq - 1), sa, sb: its seeds. out (nq, k),
   padded past n. random: 0 "index", 1 "random" with the seeds, 2 "random" before the call's
   seed draw (sa, sb unused): each row whose result needs the tie keys is marked
   out_i[r k] = -2 and counted, the others resolved (with no tie among their k + 1 the keys
   change nothing), so that a refused call (-2) has drawn nothing and the caller draws the seeds
   only then, for a second call on the marked rows.
   Returns 0 (random 0, 1) or the marked count (2), -1 out of memory, -2 for a non-finite query. */
int64_t lq_search_ties(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n, const uint64_t* cols,
                       int64_t k, int64_t random, uint32_t sa, uint32_t sb, const int64_t* rows, float* out_d,
                       int64_t* out_i) {
    uint32_t ha = seed_state(sa), hb = seed_state(sb);
    for (int64_t i = 0; i < nq * D; i++) if (!isfinite(Q[i])) return -2;
    int64_t w = k + 1 < n ? k + 1 : n, nblocks = (n + LANES - 1) / LANES;
    if (w > SL || k < 1) return -1;
    float td[SL * 8];
    int64_t ti[SL * 8];
    float* dense = NULL; tentry* sel = NULL; int64_t* tied_at = NULL; float* scratch = NULL;
    int64_t status = 0, marked = 0;
    for (int64_t r0 = 0; r0 < nq && status == 0; r0 += 8) {
        int64_t G = nq - r0 < 8 ? nq - r0 : 8;
        if (lq_l1_topk_cols(Q + r0 * D, G, D, P, n, 0, nblocks, w, cols, td, ti) != 0) { status = -1; break; }
        for (int64_t g = 0; g < G; g++) {
            int64_t r = r0 + g;
            const float* d = td + g * w;
            const int64_t* ix = ti + g * w;
            int64_t kk = k < w ? k : w, tie = w > k && d[k] == d[k - 1] && isfinite(d[k - 1]);
            for (int64_t j = 1; !tie && j < kk; j++) if (d[j] == d[j - 1] && isfinite(d[j])) tie = 1;
            float* od = out_d + r * k;
            int64_t* oi = out_i + r * k;
            if (!tie) {
                for (int64_t j = 0; j < k; j++) { od[j] = j < kk ? d[j] : INFINITY; oi[j] = j < kk ? ix[j] : -1; }
                continue;
            }
            if (random == 2) { oi[0] = -2; marked++; continue; }  /* its tie keys need the seeds: later */
            if (!dense) {
                int64_t np_ = nblocks * LANES;
                dense = (float*)malloc(sizeof(float) * np_); scratch = (float*)malloc(sizeof(float) * np_);
                sel = (tentry*)malloc(sizeof(tentry) * np_); tied_at = (int64_t*)malloc(sizeof(int64_t) * np_);
                if (!dense || !scratch || !sel || !tied_at) { status = -1; break; }
            }
            if (lq_l1_dense(Q + r * D, 1, D, P, n, dense) != 0) { status = -1; break; }
            select_row(dense, n, k, (int)random, tie_row_of((int)random, ha, hb, (uint64_t)(rows ? rows[r] : r)),
                       scratch, sel, tied_at, od, oi);
        }
    }
    free(dense); free(scratch); free(sel); free(tied_at);
    return status < 0 ? status : marked;
}

/* ------------------------------------------------------------------ tie selection of a few rows
   lq_select_ties's results for a small call, in (at most) two passes over each row's distances
   and without the per-call Python around it:
     mode 0 ("index"), 3 ("random", seeds given): every row resolved;
     mode 1 ("random", before the call's seed draw): the rows whose result does not depend on
       the tie keys resolved; each other row marked out_i[r w] = -2 and counted;
     mode 2 ("random", after the draw): the rows marked by mode 1 resolved.
   The draw comes between modes 1 and 2 so that a refused call (non-finite) draws nothing, as on
   the general path. A row's first pass keeps its m = min(w + 1, n) smallest (distance, index)
   (scan order: stable) by a sorted list and one vector compare per 16 distances; with no two
   equal distances among the first min(w, n) and the (w + 1)-th above the w-th, those are the
   result whatever the tie keys; ties among the first w only need their keys ordered; a tie at
   the w-th distance takes select_row (every entry at that distance). seeds: int64 [2] (the
   call's draw_tie_seeds, read in modes 2 and 3), rows: the rows' numbers in their call.
   Returns the marked count (mode 1) or 0; -1 out of memory; -2 when a row's first distance is
   not finite or a distance is NaN (the general path refuses such queries or searches the
   overflowed distances itself; outputs then unspecified). */
#define FEW_LIST 32

typedef struct { float* scratch; tentry* sel; int64_t* tied_at; } few_work;

static int few_work_get(few_work* wk, int64_t n) {
    if (wk->sel) return 0;
    char* block = (char*)malloc((sizeof(float) + sizeof(tentry) + sizeof(int64_t)) * (size_t)n);
    if (!block) return -1;
    wk->sel = (tentry*)block;
    wk->tied_at = (int64_t*)(block + sizeof(tentry) * (size_t)n);
    wk->scratch = (float*)(block + (sizeof(tentry) + sizeof(int64_t)) * (size_t)n);
    return 0;
}

/* (x, index) into the sorted list td / ti at slot `slot` or before it, after every entry of
   equal distance (entries from `slot` on are dropped). */
static inline void few_insert(float* td, int64_t* ti, int64_t slot, float x, int64_t index) {
    int64_t j = slot;
    while (j > 0 && x < td[j - 1]) { td[j] = td[j - 1]; ti[j] = ti[j - 1]; j--; }
    td[j] = x; ti[j] = index;
}

/* Row d's result into od / oi; t NULL: no tie keys yet (returns 1 where they are needed). */
static int64_t few_row(const float* d, int64_t n, int64_t w, int random, const tie_row* t, few_work* wk,
                       float* od, int64_t* oi) {
    int64_t wn = w < n ? w : n, m = w < n ? w + 1 : n;
    for (int64_t j = wn; j < w; j++) { od[j] = INFINITY; oi[j] = -1; }
    if (wn == 0) return 0;
    if (!isfinite(d[0])) return -2;
    if (m > FEW_LIST) {  /* wide: select_row's passes (after a NaN check) */
        for (int64_t i = 0; i < n; i++) if (d[i] != d[i]) return -2;
        if (random && !t) return 1;
        if (few_work_get(wk, n) != 0) return -1;
        tie_row none = { 0, 0, 0 };
        select_row(d, n, w, random, t ? *t : none, wk->scratch, wk->sel, wk->tied_at, od, oi);
        return 0;
    }
    float td[FEW_LIST];
    int64_t ti[FEW_LIST], i = 0;
    for (; i < m; i++) {
        if (d[i] != d[i]) return -2;
        few_insert(td, ti, i, d[i], i);
    }
    for (; i < n; i += LANES) {
        int64_t stop = i + LANES < n ? i + LANES : n;
        uint32_t hit;
        if (stop - i == LANES) {  /* the lanes below the list's last (a superset of those that enter) */
            vec v = VLOAD(d + i);
            if (VLESS_EQ((lanemask)0xFFFF, v, INFINITY) != (lanemask)0xFFFF) return -2;
            hit = (uint32_t)VLESS((lanemask)0xFFFF, v, td[m - 1]);
        } else {
            hit = 0;
            for (int64_t q = i; q < stop; q++) {
                if (d[q] != d[q]) return -2;
                hit |= (uint32_t)(d[q] < td[m - 1]) << (q - i);
            }
        }
        for (; hit; hit &= hit - 1) {
            int64_t q = i + __builtin_ctz(hit);
            float x = d[q];
            if (x < td[m - 1]) few_insert(td, ti, m - 1, x, q);
        }
    }
    int inner = 0, boundary = random && m > wn && td[wn] == td[wn - 1];
    for (int64_t j = 1; random && !inner && j < wn; j++) inner = td[j] == td[j - 1];
    if (!inner && !boundary) {  /* by (distance, index): the result */
        for (int64_t j = 0; j < wn; j++) { od[j] = td[j]; oi[j] = ti[j]; }
        return 0;
    }
    if (!t) return 1;
    if (boundary) {
        if (few_work_get(wk, n) != 0) return -1;
        select_row(d, n, w, 1, *t, wk->scratch, wk->sel, wk->tied_at, od, oi);
        return 0;
    }
    tentry sel[FEW_LIST];  /* the first wn are the set; their order by (distance, key, index) */
    for (int64_t j = 0; j < wn; j++) {
        tentry e = { td[j], ti[j], tie_key(*t, ti[j]) };
        tentry_insert(sel, 0, j, e);
    }
    for (int64_t j = 0; j < wn; j++) { od[j] = sel[j].d; oi[j] = sel[j].i; }
    return 0;
}

int64_t lq_select_ties_few(const float* Dm, int64_t nq, int64_t n, int64_t w, int64_t mode, const int64_t* seeds,
                           const int64_t* rows, float* out_d, int64_t* out_i) {
    int random = mode != 0, keyed = mode >= 2;
    uint32_t ha = 0, hb = 0;
    if (keyed) { ha = seed_state((uint32_t)seeds[0]); hb = seed_state((uint32_t)seeds[1]); }
    few_work wk = { NULL, NULL, NULL };
    int64_t marked = 0, status = 0;
    for (int64_t r = 0; r < nq && status >= 0; r++) {
        float* od = out_d + r * w;
        int64_t* oi = out_i + r * w;
        if (mode == 2 && oi[0] != -2) continue;
        tie_row t = tie_row_of(random, ha, hb, (uint64_t)rows[r]);
        int64_t found = few_row(Dm + r * n, n, w, random, keyed ? &t : NULL, &wk, od, oi);
        if (found < 0) status = found;
        else if (found) { oi[0] = -2; marked++; }
    }
    free(wk.sel);
    return status < 0 ? status : marked;
}
