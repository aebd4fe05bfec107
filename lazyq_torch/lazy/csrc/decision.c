/* The lazy-Q decision in one call (lazyq_torch.lazy.kernel): both searches of a decision, their
   tie-breaking and the aggregation, equal bit for bit to two searches of the kernel matchers
   (DESIGN §4). The distance scans and lq_unique_rows are knn.c's. */
#include "knn.h"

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

/* out[0..w) = the n (<= w) entries (ld, li) ordered by the tie rule; padding -1. buf: w entries. */
static void order_entries(const float* ld, const int64_t* li, int64_t n, int64_t w, tie_row t, tentry* buf,
                          int64_t* out) {
    for (int64_t j = 0; j < n; j++) {
        tentry e = { ld[j], li[j], t.random ? tie_key(t, li[j]) : 0 };
        tentry_insert(buf, 0, j, e);
    }
    for (int64_t j = 0; j < n; j++) out[j] = buf[j].i;
    for (int64_t j = n; j < w; j++) out[j] = -1;
}

/* Offer the lanes m of v (entries base + l, the largest indices so far) to the sorted list
   (w <= SL) while they stay below the admission bound; returns the new bound, at most cap. */
static inline float sl_offer_lanes(float* ld, int32_t* li, int64_t w, vec v, lanemask m, int64_t base,
                                   float worst, float cap) {
    float tmp[LANES];
    VSTORE(tmp, v);
    do {
        int l = __builtin_ctz((unsigned)m);
        m &= m - 1;
        if (tmp[l] < worst) {
            worst = sl_offer(ld, li, w, tmp[l], (int32_t)(base + l));
            if (worst > cap) worst = cap;
        }
    } while (m);
    return worst;
}

/* Canonical top-w of a dense row of n values: ascending by (value, index), padded (+inf, -1).
   row is readable up to a multiple of LANES (lanes past n are ignored). */
static void row_topw(const float* row, int64_t n, int64_t w, float* out_d, int64_t* out_i) {
    if (w <= SL) {
        float ld[SL]; int32_t li[SL];
        sl_init(ld, li);
        float worst = INFINITY;
        for (int64_t base = 0; base < n; base += LANES) {
            lanemask valid = valid_lanes(base, n);
            vec v = VLOAD(row + base);
            lanemask m = VLESS(valid, v, worst);
            if (m) worst = sl_offer_lanes(ld, li, w, v, m, base, worst, INFINITY);
        }
        sl_finish(ld, li, w, out_d, out_i);
        return;
    }
    heap_init(out_d, out_i, w);
    for (int64_t j = 0; j < n; j++) heap_offer(out_d, out_i, w, row[j], j);
    heap_finish(out_d, out_i, w);
}

/* Canonical top-w, among the entries whose key distance (ds_i + |x0 - Y0_i|) + |x1 - Y1_i| is
   below admit, of the n entries (ds: their situation distances, Y0, Y1: their weighted actions):
   ascending by (distance, index), padded with (+inf, -1). ds, Y0 and Y1 are readable up to a
   multiple of LANES (lanes past n are ignored). */
static void key_topw(const float* ds, const float* Y0, const float* Y1, int64_t n, float x0, float x1,
                     int64_t w, float admit, float* out_d, int64_t* out_i) {
    vec vx0 = VSET1(x0), vx1 = VSET1(x1);
    if (w <= SL) {
        float ld[SL]; int32_t li[SL];
        sl_init(ld, li);
        float worst = admit;
        for (int64_t base = 0; base < n; base += LANES) {
            lanemask valid = valid_lanes(base, n);
            vec v = VADD(VADD(VLOAD(ds + base), VABSDIFF(vx0, VLOAD(Y0 + base))), VABSDIFF(vx1, VLOAD(Y1 + base)));
            lanemask m = VLESS(valid, v, worst);
            if (m) worst = sl_offer_lanes(ld, li, w, v, m, base, worst, admit);
        }
        sl_finish(ld, li, w, out_d, out_i);
        return;
    }
    heap_init(out_d, out_i, w);
    for (int64_t i = 0; i < n; i++) {
        float v = (ds[i] + fabsf(x0 - Y0[i])) + fabsf(x1 - Y1[i]);
        if (v < admit) heap_offer(out_d, out_i, w, v, i);
    }
    heap_finish(out_d, out_i, w);
}

/* Merge (d, i) into the canonical ascending list (ld, li) of w entries (padding +inf / -1). */
static inline void canonical_offer(float* ld, int64_t* li, int64_t w, float d, int64_t i) {
    if (!(d < ld[w - 1] || (d == ld[w - 1] && (li[w - 1] < 0 || i < li[w - 1])))) return;
    int64_t j = w - 1;
    while (j > 0 && (ld[j - 1] > d || (ld[j - 1] == d && (li[j - 1] < 0 || li[j - 1] > i)))) {
        ld[j] = ld[j - 1]; li[j] = li[j - 1]; j--;
    }
    ld[j] = d; li[j] = i;
}

/* The tie state of one top-w search of a distinct query: its canonical top-(w + 1) (rd, ri:
   width entries) and, when the (w + 1)-th distance ties with the w-th (kth), the entries nearer
   than kth (near_d, near_i) and those at kth (tied, in index order), built on first use from the
   dense distances pool_d of entries 0 .. n_pool - 1. */
typedef struct {
    const float* rd; const int64_t* ri; int64_t width, w;
    const float* pool_d; int64_t n_pool;
    int boundary, runs, built;
    int64_t n_near, n_tied; float* near_d; int64_t* near_i; uint32_t* tied; uint32_t* hashes;
    uint64_t* sel_key; uint32_t* sel_id;  /* w entries each */
} tie_search;

static void tie_search_init(tie_search* s, const float* rd, const int64_t* ri, int64_t width, int64_t w,
                            float* near_d, int64_t* near_i, uint32_t* tied, uint32_t* hashes,
                            uint64_t* sel_key, uint32_t* sel_id) {
    s->rd = rd; s->ri = ri; s->width = width; s->w = w;
    s->sel_key = sel_key; s->sel_id = sel_id;
    s->pool_d = NULL; s->n_pool = 0;
    s->near_d = near_d; s->near_i = near_i; s->tied = tied; s->hashes = hashes;
    s->built = 0; s->n_near = 0; s->n_tied = 0;
    s->boundary = width > w && rd[w] == rd[w - 1] && isfinite(rd[w - 1]);
    int64_t have = width < w ? width : w;
    s->runs = 0;
    for (int64_t j = 1; j < have; j++) if (rd[j] == rd[j - 1] && isfinite(rd[j])) { s->runs = 1; break; }
}

/* Split the dense row v[0..n) at kth: the entries below it (values and indices) and those equal
   to it (indices), both in index order. */
static void split_at(const float* v, int64_t n, float kth, float* near_d, int64_t* near_i, int64_t* n_near,
                     uint32_t* tied, int64_t* n_tied) {
    int64_t nn = 0, nt = 0, j = 0;
#if defined(__AVX512F__)
    const __m512i lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
    const __m512 vk = _mm512_set1_ps(kth);
    for (; j < n; j += LANES) {
        __mmask16 valid = n - j >= LANES ? (__mmask16)0xFFFF : (__mmask16)((1u << (n - j)) - 1u);
        __m512 x = _mm512_maskz_loadu_ps(valid, v + j);
        __mmask16 lt = _mm512_mask_cmp_ps_mask(valid, x, vk, _CMP_LT_OQ);
        __mmask16 eq = _mm512_mask_cmp_ps_mask(valid, x, vk, _CMP_EQ_OQ);
        while (lt) {
            int l = __builtin_ctz((unsigned)lt);
            lt &= lt - 1;
            near_d[nn] = v[j + l]; near_i[nn++] = j + l;
        }
        _mm512_mask_compressstoreu_epi32(tied + nt, eq, _mm512_add_epi32(lane, _mm512_set1_epi32((int)j)));
        nt += __builtin_popcount((unsigned)eq);
    }
#else
    for (; j < n; j++) {
        if (v[j] < kth) { near_d[nn] = v[j]; near_i[nn++] = j; }
        else if (v[j] == kth) tied[nt++] = (uint32_t)j;
    }
#endif
    *n_near = nn; *n_tied = nt;
}

/* pass[0..) = the positions j < T with h[j] < cut (cut <= 2^32 - 1), in order; returns their count. */
static int64_t below_cut(const uint32_t* h, int64_t T, uint32_t cut, int32_t* pass) {
    int64_t count = 0, j = 0;
#if defined(__AVX512F__)
    const __m512i lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
    const __m512i vc = _mm512_set1_epi32((int)cut);
    for (; j < T; j += LANES) {
        __mmask16 valid = T - j >= LANES ? (__mmask16)0xFFFF : (__mmask16)((1u << (T - j)) - 1u);
        __m512i x = _mm512_maskz_loadu_epi32(valid, h + j);
        __mmask16 m = _mm512_mask_cmplt_epu32_mask(valid, x, vc);
        _mm512_mask_compressstoreu_epi32(pass + count, m, _mm512_add_epi32(lane, _mm512_set1_epi32((int)j)));
        count += __builtin_popcount((unsigned)m);
    }
#else
    for (; j < T; j++) { pass[count] = (int32_t)j; count += h[j] < cut; }
#endif
    return count;
}

/* Boundary rows: every entry nearer than kth, then the w - n_near tied entries of smallest
   (key, index) ("random") or index ("index"). The keys' high halves are hashed in one
   vectorisable pass; the low half is computed only for entries that can enter. */
static void select_boundary(tie_search* s, tie_row t, tentry* buf, int64_t* out) {
    int64_t w = s->w, near = s->n_near, m = w - near, T = s->n_tied, count = 0;
    float kth = s->rd[w - 1];
    const uint32_t* tied = s->tied;
    tentry* chosen = buf + near;
    if (t.random) {
        uint32_t* h = s->hashes;
        uint32_t a = t.a;
        for (int64_t j = 0; j < T; j++) h[j] = mix32(a ^ tied[j]);
        /* The m smallest keys have the m smallest high halves (up to equal ones): keep only the
           entries below a cut that about m + 2 sqrt(m) + 4 of the T uniform hashes pass (exact
           whenever at least m pass; otherwise every entry is examined). */
        int64_t expect = m + 2 * (int64_t)sqrt((double)m) + 4;
        uint64_t cut = T > 2 * expect ? ((uint64_t)expect << 32) / (uint64_t)T : (1ull << 32);
        int64_t n_pass = 0;
        int32_t* pass = (int32_t*)(h + T);
        if (cut < (1ull << 32)) n_pass = below_cut(h, T, (uint32_t)cut, pass);
        if (n_pass < m) { n_pass = T; for (int64_t j = 0; j < T; j++) pass[j] = (int32_t)j; }
        /* the m smallest (key, index), ascending, by insertion into (sk, si) */
        uint64_t* sk = s->sel_key;
        uint32_t* si = s->sel_id;
        for (int64_t q = 0; q < n_pass; q++) {
            int64_t j = pass[q];
            uint64_t high = (uint64_t)h[j] << 31;
            if (count == m && high > sk[m - 1]) continue;  /* the low half is < 2^31 */
            uint64_t key = high | (uint64_t)(mix32(t.b ^ tied[j]) >> 1);
            uint32_t id = tied[j];
            int64_t pos;
            if (count < m) pos = count++;
            else if (key < sk[m - 1] || (key == sk[m - 1] && id < si[m - 1])) pos = m - 1;
            else continue;
            while (pos > 0 && (key < sk[pos - 1] || (key == sk[pos - 1] && id < si[pos - 1]))) {
                sk[pos] = sk[pos - 1]; si[pos] = si[pos - 1]; pos--;
            }
            sk[pos] = key; si[pos] = id;
        }
        for (int64_t j = 0; j < m; j++) { tentry e = { kth, (int64_t)si[j], sk[j] }; chosen[j] = e; }
    } else {
        for (int64_t j = 0; j < m; j++) { tentry e = { kth, (int64_t)tied[j], 0 }; chosen[j] = e; }
    }
    order_entries(s->near_d, s->near_i, near, near, t, buf, out);  /* buf[near..w): the chosen, in order */
    for (int64_t j = near; j < w; j++) out[j] = buf[j].i;
}

/* out (w,) = the row's entries by the tie rule t. */
static void tie_search_row(tie_search* s, tie_row t, tentry* buf, int64_t* out) {
    int64_t w = s->w, have = s->width < w ? s->width : w;
    if (s->boundary) {
        if (!s->built) {
            split_at(s->pool_d, s->n_pool, s->rd[w - 1], s->near_d, s->near_i, &s->n_near, s->tied, &s->n_tied);
            s->built = 1;
        }
        select_boundary(s, t, buf, out);
        return;
    }
    if (!s->runs || !t.random) {  /* canonical order is the rule's order */
        for (int64_t j = 0; j < have; j++) out[j] = s->ri[j];
        for (int64_t j = have; j < w; j++) out[j] = -1;
        return;
    }
    int64_t n = 0;
    for (int64_t j = 0; j < have; j++) if (s->ri[j] >= 0) n++;
    order_entries(s->rd, s->ri, n, w, t, buf, out);
}

/* lazyq_torch.aggregators over the utilities U of each (robot, candidate)'s similar set and the
   action comparator, as LazyQPolicy computes them with torch: aggregation 1 = min, 2 = mean
   (sum / count; exact sums of the integer utilities), 3 = max; -inf for a set without a valid
   entry and for a padded candidate; best = the first candidate of the greatest bound. */
/* The bound of one similar set (k entries, -1 padding): -inf without a valid entry. */
static inline float set_bound(const int64_t* set, int64_t k, const float* U, int64_t aggregation) {
    float acc = aggregation == 1 ? INFINITY : (aggregation == 3 ? -INFINITY : 0.0f);
    int64_t count = 0;
    for (int64_t j = 0; j < k; j++) {
        if (set[j] < 0) continue;
        float v = U[set[j]];
        if (aggregation == 1) acc = v < acc ? v : acc;
        else if (aggregation == 3) acc = v > acc ? v : acc;
        else acc = acc + v;
        count++;
    }
    return count ? (aggregation == 2 ? acc / (float)count : acc) : -INFINITY;
}

static void aggregate_rows(const int64_t* rows, int64_t n_rows, int64_t K, int64_t k, const int64_t* candidates,
                           const int64_t* similar, const float* U, int64_t aggregation, float* bounds, int64_t* best) {
    for (int64_t r = 0; r < n_rows; r++) {
        int64_t b = rows[r], choice = 0;
        for (int64_t c = 0; c < K; c++) {
            float value = candidates[b * K + c] >= 0 ? set_bound(similar + (b * K + c) * k, k, U, aggregation) : -INFINITY;
            bounds[b * K + c] = value;
            if (value > bounds[b * K + choice]) choice = c;
        }
        best[b] = choice;
    }
}

/* A key search's tie state from its canonical list (sd, si); on a boundary tie, its pool: the key
   distances of every entry to [s, y_e] (keyd). */
static void pair_ties(tie_search* ks, const float* sd, const int64_t* si, int64_t ws, int64_t k, const float* ds,
                      const float* Y0, const float* Y1, const float* A, int64_t N, int64_t e, float* keyd,
                      float* list_d, int64_t* list_i, uint32_t* tied, uint32_t* hashes, uint64_t* sel_key,
                      uint32_t* sel_id) {
    tie_search_init(ks, sd, si, ws < N ? ws : N, k, list_d, list_i, tied, hashes, sel_key, sel_id);
    if (ks->boundary) {
        float x0 = A[2 * e], x1 = A[2 * e + 1];
        for (int64_t i = 0; i < N; i++) keyd[i] = (ds[i] + fabsf(x0 - Y0[i])) + fabsf(x1 - Y1[i]);
        ks->pool_d = keyd; ks->n_pool = N;
    }
}

/* The canonical top-ws (sd, si) of the key [s, y_e] for a situation s with distances ds to the
   entries and canonical top-wc (cd, ci): only entries below a bound of the k-th distance are
   admitted (the largest key distance of e's precomputed near entries), and when that bound is
   below the situation's (K+1)-th distance only the wc candidates are checked. */
static void pair_scan(const float* ds, const float* Y0, const float* Y1, const float* A, const int64_t* neighbours,
                      int64_t N, int64_t k, int64_t ws, int64_t wc, const float* cd, const int64_t* ci, int64_t e,
                      float* sd, int64_t* si) {
    float x0 = A[2 * e], x1 = A[2 * e + 1];
    /* k entries at key distances <= bound: the k-th distance is at most bound */
    float bound = neighbours ? -INFINITY : INFINITY;
    for (int64_t j = 0; neighbours && j < k; j++) {
        int64_t i = neighbours[e * k + j];
        if (i < 0) { bound = INFINITY; break; }
        float v = (ds[i] + fabsf(x0 - Y0[i])) + fabsf(x1 - Y1[i]);
        if (v > bound) bound = v;
    }
    float admit = isfinite(bound) ? nextafterf(bound, INFINITY) : INFINITY;
    if (wc == N || admit <= cd[wc - 1]) {
        /* Every entry outside the situation's canonical top-wc has a situation distance
           >= cd[wc - 1] >= admit, hence a key distance >= admit: only those wc entries
           can enter (with k = 1 the bound is the candidate's own distance: the usual case). */
        for (int64_t j = 0; j < ws; j++) { sd[j] = INFINITY; si[j] = -1; }
        for (int64_t j = 0; j < wc; j++) {
            int64_t i = ci[j];
            if (i < 0) continue;
            float v = (ds[i] + fabsf(x0 - Y0[i])) + fabsf(x1 - Y1[i]);
            if (v < admit) canonical_offer(sd, si, ws, v, i);
        }
    } else {
        key_topw(ds, Y0, Y1, N, x0, x1, ws, admit, sd, si);
    }
}

#define MAX_LEVELS 4

/* The index of the utility level vstar: the g entries of utility > vstar (their indices at
   level_list + level Np, their weighted actions at level_y + 2 level Np and + (2 level + 1) Np,
   zero padded to Np), made on first use; -1 when MAX_LEVELS levels are in use. */
static int64_t utility_level(float vstar, const float* U, const float* Y0, const float* Y1, int64_t N, int64_t Np,
                             int64_t* n_levels, float* level_value, int64_t* level_count, int32_t* level_list,
                             float* level_y) {
    for (int64_t level = 0; level < *n_levels; level++) if (level_value[level] == vstar) return level;
    if (*n_levels == MAX_LEVELS) return -1;
    int64_t level = (*n_levels)++, g = 0;
    int32_t* gl = level_list + level * Np;
    float *gy0 = level_y + 2 * level * Np, *gy1 = gy0 + Np;
    for (int64_t i = 0; i < N; i++)
        if (U[i] > vstar) { gy0[g] = Y0[i]; gy1[g] = Y1[i]; gl[g++] = (int32_t)i; }
    for (int64_t q = g; q < Np; q++) { gy0[q] = 0.0f; gy1[q] = 0.0f; gl[q] = 0; }
    level_value[level] = vstar; level_count[level] = g;
    return level;
}

/* For the min aggregation: whether candidate entry e's bound (the least utility of its k nearest
   keys) is certainly <= vstar, without its scan. G = the g entries of utility > vstar (gl, their
   weighted actions gy0, gy1, each padded to a multiple of LANES); the bound exceeds vstar only if
   all k nearest keys are in G: impossible when g < k, or when an entry outside G (e itself, or
   one of its precomputed near entries) is strictly nearer than the k-th nearest member of G,
   i.e. when fewer than k members of G are within the distance dw of the nearest such witness
   (a witness nearer than the k-th member comes before it in any tie order). */
static int bound_refuted(const float* ds, const float* Y0, const float* Y1, const float* A, const float* U,
                         const int64_t* neighbours, int64_t k, int64_t e, float vstar, const int32_t* gl,
                         const float* gy0, const float* gy1, int64_t g) {
    if (g < k) return 1;
    float x0 = A[2 * e], x1 = A[2 * e + 1];
    float dw = U[e] > vstar ? INFINITY : ds[e];  /* e's own key distance: ds[e] + 0 + 0 */
    for (int64_t j = 0; neighbours && j < k; j++) {
        int64_t i = neighbours[e * k + j];
        if (i < 0 || U[i] > vstar) continue;
        float v = (ds[i] + fabsf(x0 - Y0[i])) + fabsf(x1 - Y1[i]);
        if (v < dw) dw = v;
    }
    if (!(dw < INFINITY)) return 0;
    int64_t within = 0;
#if defined(__AVX512F__)
    const __m512 vx0 = _mm512_set1_ps(x0), vx1 = _mm512_set1_ps(x1), vdw = _mm512_set1_ps(dw);
    for (int64_t q = 0; q < g; q += LANES) {
        __mmask16 valid = g - q >= LANES ? (__mmask16)0xFFFF : (__mmask16)((1u << (g - q)) - 1u);
        __m512i idx = _mm512_maskz_loadu_epi32(valid, gl + q);
        __m512 d = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), valid, idx, ds, 4);
        d = _mm512_add_ps(_mm512_add_ps(d, _mm512_abs_ps(_mm512_sub_ps(vx0, _mm512_loadu_ps(gy0 + q)))),
                          _mm512_abs_ps(_mm512_sub_ps(vx1, _mm512_loadu_ps(gy1 + q))));
        within += __builtin_popcount((unsigned)_mm512_mask_cmp_ps_mask(valid, d, vdw, _CMP_LE_OQ));
        if (within >= k) return 0;
    }
#else
    for (int64_t q = 0; q < g; q++) {
        int64_t i = gl[q];
        if ((ds[i] + fabsf(x0 - gy0[q])) + fabsf(x1 - gy1[q]) <= dw && ++within >= k) return 0;
    }
#endif
    return 1;
}

/* The two searches of a lazy-Q decision (DESIGN §4) for robots Q (B, D), rows row0 .. row0 + B - 1
   of the call: candidates (B, K), the K nearest entries by situation; similar (B, K, k), for each
   (robot, candidate c) the k nearest entries to the key [s, A[max(c, 0)]] in the key space
   [s_i, A_i] (A: the weighted actions, (N, 2)). Each search breaks ties by its rule and seeds as
   lazyq_torch.matchers.ties does (key rows: (row0 + b) K + c), over the distances the kernel
   searches compute, so the result equals two searches of the kernel matchers bit for bit.

   Per distinct situation (robots with bit-equal situations share everything but their tie
   keys): the dense situation distances ds (8 queries at a time), the candidates from them, and
   for each distinct candidate entry e one scan of the key distances ds_i + |y_e - y_i|_1 that
   admits only entries below a bound of the k-th distance: the largest key distance of e's
   precomputed near entries (neighbours (N, k), or NULL for no bound). A boundary tie gathers
   every entry at the k-th distance once per distinct search; each row then picks its own.
   Y: the weighted actions by column (2, N). block_cols: lq_block_columns of P, or NULL (then
   computed here when D <= 64). candidates, similar, bounds, best may be NULL (then
   allocated here); with chosen (B, 2) given, the chosen candidates' rows of action_table. With
   the min aggregation and neither similar nor bounds asked for, a robot's candidates are taken
   in order and one is searched only when its bound could exceed the best so far (see
   bound_refuted): the same choice, most scans skipped. Returns 0, -1 without memory, -2 for a
   non-finite query. */
int64_t lq_lazy_sets(const float* Q, int64_t B, int64_t D, const float* P, const float* A, const float* Y,
                     const int64_t* neighbours, int64_t N, int64_t K, int64_t k, int64_t random_c, uint32_t ca, uint32_t cb,
                     int64_t random_s, uint32_t sa, uint32_t sb, int64_t row0,
                     int64_t* candidates, int64_t* similar, const float* utilities, int64_t aggregation,
                     float* bounds, int64_t* best, const float* action_table, float* chosen,
                     const uint64_t* block_cols) {
    if (B <= 0) return 0;
    for (int64_t i = 0; i < B * D; i++) if (!isfinite(Q[i])) return -2;
    int64_t wc = K + 1 < N ? K + 1 : N, ws = k + 1, wmax = K > k ? K : k;
    int64_t nblocks = (N + LANES - 1) / LANES, Np = nblocks * LANES, status = -1, U = 0;
    uint32_t hca = seed_state(ca), hcb = seed_state(cb), hsa = seed_state(sa), hsb = seed_state(sb);
    int64_t *inverse = NULL, *first = NULL, *row_start = NULL, *row_list = NULL, *stamp = NULL, *pair_of = NULL,
            *pair_entry = NULL, *slot_pair = NULL, *slot_start = NULL, *slot_list = NULL, *list_i = NULL,
            *ci = NULL, *si = NULL;
    float *Qu = NULL, *ds8 = NULL, *list_d = NULL, *keyd = NULL, *cd = NULL, *sd = NULL;
    uint32_t *tied = NULL, *hashes = NULL;
    uint64_t *own_cols = NULL, *sel_key = NULL;
    const uint64_t* cols = block_cols;
    uint32_t* sel_id = NULL;
    float* Yp = NULL;  /* the weighted actions by column, each padded to Np with zeros */
    const float *Y0 = NULL, *Y1 = NULL;
    tentry* buf = NULL;
#define LQ_ALLOC(p, type, count) do { p = (type*)malloc(sizeof(type) * ((count) > 0 ? (count) : 1)); if (!p) goto done; } while (0)
    int64_t *own_candidates = NULL, *own_similar = NULL, *own_best = NULL;
    float* own_bounds = NULL;
    /* The decision alone with the min aggregation (no sets or bounds asked for): candidates
       whose bound cannot beat the best so far are not searched (bound_refuted). */
    int prune = aggregation == 1 && chosen && utilities && !similar && !bounds && N > k && k <= 64;
    int64_t n_levels = 0, *level_count = NULL;
    float *level_value = NULL, *level_y = NULL, *pair_d = NULL;
    int64_t* pair_i = NULL;
    int32_t* level_list = NULL;
    uint8_t* pair_done = NULL;
    int8_t* pair_refuted = NULL;
    if (!candidates) { LQ_ALLOC(own_candidates, int64_t, B * K); candidates = own_candidates; }
    if (!similar) { LQ_ALLOC(own_similar, int64_t, B * K * k); similar = own_similar; }
    if (aggregation && !bounds) { LQ_ALLOC(own_bounds, float, B * K); bounds = own_bounds; }
    if (aggregation && !best) { LQ_ALLOC(own_best, int64_t, B); best = own_best; }
    if (prune) {
        LQ_ALLOC(level_count, int64_t, MAX_LEVELS); LQ_ALLOC(level_value, float, MAX_LEVELS);
        LQ_ALLOC(level_list, int32_t, MAX_LEVELS * Np); LQ_ALLOC(level_y, float, 2 * MAX_LEVELS * Np);
        LQ_ALLOC(pair_done, uint8_t, B * K); LQ_ALLOC(pair_d, float, B * K * ws); LQ_ALLOC(pair_i, int64_t, B * K * ws);
        LQ_ALLOC(pair_refuted, int8_t, B * K * MAX_LEVELS);
    }
    LQ_ALLOC(inverse, int64_t, B); LQ_ALLOC(first, int64_t, B);
    LQ_ALLOC(ds8, float, 8 * Np); LQ_ALLOC(Yp, float, 2 * Np); LQ_ALLOC(list_d, float, N); LQ_ALLOC(list_i, int64_t, N);
    LQ_ALLOC(tied, uint32_t, N); LQ_ALLOC(hashes, uint32_t, 2 * N);
    LQ_ALLOC(keyd, float, N); LQ_ALLOC(stamp, int64_t, N); LQ_ALLOC(pair_of, int64_t, N);
    LQ_ALLOC(cd, float, wc); LQ_ALLOC(ci, int64_t, wc); LQ_ALLOC(sd, float, ws); LQ_ALLOC(si, int64_t, ws);
    LQ_ALLOC(buf, tentry, wmax + 1); LQ_ALLOC(sel_key, uint64_t, wmax + 1); LQ_ALLOC(sel_id, uint32_t, wmax + 1);
    LQ_ALLOC(pair_entry, int64_t, B * K); LQ_ALLOC(slot_pair, int64_t, B * K);
    LQ_ALLOC(slot_start, int64_t, B * K + 1); LQ_ALLOC(slot_list, int64_t, B * K);
    if (!cols && D <= 64) { LQ_ALLOC(own_cols, uint64_t, nblocks); lq_block_columns(P, D, nblocks, own_cols); cols = own_cols; }
    for (int64_t i = 0; i < 2 * Np; i++) Yp[i] = 0.0f;
    memcpy(Yp, Y, sizeof(float) * N); memcpy(Yp + Np, Y + N, sizeof(float) * N);
    Y0 = Yp; Y1 = Yp + Np;
    U = lq_unique_rows(Q, B, D, inverse, first);
    if (U < 0) goto done;
    LQ_ALLOC(Qu, float, U * D);
    for (int64_t u = 0; u < U; u++) memcpy(Qu + u * D, Q + first[u] * D, sizeof(float) * D);
    /* rows of each distinct situation (CSR) */
    LQ_ALLOC(row_start, int64_t, U + 1); LQ_ALLOC(row_list, int64_t, B);
    for (int64_t u = 0; u <= U; u++) row_start[u] = 0;
    for (int64_t b = 0; b < B; b++) row_start[inverse[b] + 1]++;
    for (int64_t u = 0; u < U; u++) row_start[u + 1] += row_start[u];
    for (int64_t u = 0; u < U; u++) first[u] = row_start[u];
    for (int64_t b = 0; b < B; b++) row_list[first[inverse[b]]++] = b;
    for (int64_t i = 0; i < N; i++) stamp[i] = -1;

    for (int64_t g0 = 0; g0 < U; g0 += 8) {
        int64_t G = U - g0 < 8 ? U - g0 : 8;
        if (cols) {
            if (G == 8) sparse_scan(8, Qu + g0 * D, D, P, Np, 0, nblocks, cols, ds8);
            else for (int64_t g = 0; g < G; g++) sparse_scan(1, Qu + (g0 + g) * D, D, P, Np, 0, nblocks, cols, ds8 + g * Np);
        } else if (G == 8) dense_scan(8, Qu + g0 * D, D, P, Np, 0, nblocks, ds8);
        else for (int64_t g = 0; g < G; g++) dense_scan(1, Qu + (g0 + g) * D, D, P, Np, 0, nblocks, ds8 + g * Np);
        for (int64_t g = 0; g < G; g++) {
            int64_t u = g0 + g;
            const float* ds = ds8 + g * Np;  /* lanes N .. Np - 1: distances to the zero padding */
            /* candidates of the rows of u */
            row_topw(ds, N, wc, cd, ci);
            tie_search cs;
            tie_search_init(&cs, cd, ci, wc, K, list_d, list_i, tied, hashes, sel_key, sel_id);
            cs.pool_d = ds; cs.n_pool = N;
            int64_t n_pairs = 0;
            for (int64_t r = row_start[u]; r < row_start[u + 1]; r++) {
                int64_t b = row_list[r];
                tie_search_row(&cs, tie_row_of((int)random_c, hca, hcb, (uint64_t)(row0 + b)), buf, candidates + b * K);
                for (int64_t c = 0; c < K; c++) {
                    int64_t e = candidates[b * K + c];
                    if (e < 0) e = 0;
                    if (stamp[e] != u) { stamp[e] = u; pair_of[e] = n_pairs; pair_entry[n_pairs++] = e; }
                    slot_pair[(r - row_start[u]) * K + c] = pair_of[e];
                }
            }
            if (prune) {
                /* Row by row, candidates in order: a candidate is searched only when its bound
                   could beat the best so far (bound_refuted); its pair's scan is done once. */
                memset(pair_done, 0, (size_t)n_pairs);
                memset(pair_refuted, -1, (size_t)(n_pairs * MAX_LEVELS));
                for (int64_t r = row_start[u]; r < row_start[u + 1]; r++) {
                    int64_t b = row_list[r], choice = 0;
                    float vstar = -INFINITY;
                    for (int64_t c = 0; c < K; c++) {
                        int64_t e = candidates[b * K + c];
                        if (e < 0) continue;  /* padding: -inf, never above the best */
                        int64_t p = pair_of[e];
                        if (c > 0 && vstar > -INFINITY) {
                            int64_t level = utility_level(vstar, utilities, Y0, Y1, N, Np, &n_levels, level_value,
                                                          level_count, level_list, level_y);
                            if (level >= 0 && level_count[level] * 4 <= N) {
                                int8_t* known = pair_refuted + p * MAX_LEVELS + level;
                                if (*known < 0)
                                    *known = (int8_t)bound_refuted(ds, Y0, Y1, A, utilities, neighbours, k, e, vstar,
                                                                   level_list + level * Np, level_y + 2 * level * Np,
                                                                   level_y + (2 * level + 1) * Np, level_count[level]);
                                if (*known) continue;
                            }
                        }
                        if (!pair_done[p]) {
                            pair_scan(ds, Y0, Y1, A, neighbours, N, k, ws, wc, cd, ci, e, pair_d + p * ws, pair_i + p * ws);
                            pair_done[p] = 1;
                        }
                        tie_search ks;
                        pair_ties(&ks, pair_d + p * ws, pair_i + p * ws, ws, k, ds, Y0, Y1, A, N, e, keyd, list_d, list_i,
                                  tied, hashes, sel_key, sel_id);
                        int64_t* set = similar + (b * K + c) * k;
                        tie_search_row(&ks, tie_row_of((int)random_s, hsa, hsb, (uint64_t)(row0 * K + b * K + c)), buf, set);
                        float value = set_bound(set, k, utilities, 1);
                        if (value > vstar) { choice = c; vstar = value; }  /* the first greatest bound */
                    }
                    best[b] = choice;
                }
                continue;
            }
            /* slots of each pair (CSR over the local slots (r - row_start[u]) K + c) */
            int64_t n_slots = (row_start[u + 1] - row_start[u]) * K;
            for (int64_t p = 0; p <= n_pairs; p++) slot_start[p] = 0;
            for (int64_t s = 0; s < n_slots; s++) slot_start[slot_pair[s] + 1]++;
            for (int64_t p = 0; p < n_pairs; p++) slot_start[p + 1] += slot_start[p];
            for (int64_t s = 0; s < n_slots; s++) slot_list[slot_start[slot_pair[s]]++] = s;
            for (int64_t p = n_pairs; p > 0; p--) slot_start[p] = slot_start[p - 1];
            slot_start[0] = 0;
            for (int64_t p = 0; p < n_pairs; p++) {
                int64_t e = pair_entry[p];
                pair_scan(ds, Y0, Y1, A, neighbours, N, k, ws, wc, cd, ci, e, sd, si);
                tie_search ks;
                pair_ties(&ks, sd, si, ws, k, ds, Y0, Y1, A, N, e, keyd, list_d, list_i, tied, hashes, sel_key, sel_id);
                for (int64_t q = slot_start[p]; q < slot_start[p + 1]; q++) {
                    int64_t local = slot_list[q], b = row_list[row_start[u] + local / K], c = local % K;
                    int64_t slot = b * K + c;
                    tie_search_row(&ks, tie_row_of((int)random_s, hsa, hsb, (uint64_t)(row0 * K + slot)), buf,
                                   similar + slot * k);
                }
            }
            if (aggregation) aggregate_rows(row_list + row_start[u], row_start[u + 1] - row_start[u], K, k,
                                            candidates, similar, utilities, aggregation, bounds, best);
        }
    }
    if (aggregation && chosen)  /* the chosen candidate's action (the first candidate when none is valid) */
        for (int64_t b = 0; b < B; b++) {
            int64_t e = candidates[b * K + best[b]];
            e = e < 0 ? 0 : e;
            chosen[2 * b] = action_table[2 * e]; chosen[2 * b + 1] = action_table[2 * e + 1];
        }
    status = 0;
done:
#undef LQ_ALLOC
    free(inverse); free(first); free(row_start); free(row_list); free(stamp); free(pair_of); free(pair_entry);
    free(slot_pair); free(slot_start); free(slot_list); free(list_i); free(ci); free(si);
    free(Qu); free(ds8); free(list_d); free(keyd); free(cd); free(sd); free(buf); free(tied); free(hashes); free(own_cols);
    free(sel_key); free(sel_id); free(Yp);
    free(own_candidates); free(own_similar); free(own_bounds); free(own_best);
    free(level_count); free(level_value); free(level_list); free(pair_done); free(pair_d); free(pair_i); free(pair_refuted); free(level_y);
    return status;
}
