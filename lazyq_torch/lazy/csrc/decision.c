/* The lazy-Q decision in one call (lazyq_torch.lazy.kernel): both searches of a decision, their
   tie-breaking and the aggregation, equal bit for bit to two searches of the kernel matchers
   (docs/design.md §4). lq_lazy_sets runs its stages over one workspace: distinct_situations,
   situation_distances, candidates_of, pair_table, then scan_pairs and aggregate (or
   pruned_choice), and gather_chosen. The distance scans and lq_unique_rows are knn.c's. */
#include <stddef.h>

#include "knn.h"

/* The workspace's buffers come from malloc (aligned for any type) and a situation's rows are
   LANES floats apart: ALIGNED(p) says so where the vector loops read them (row_topw, key_topw,
   bound_refuted, the situation distances). Without it GCC 12 compiles the portable vector code
   of key_topw with spills that make the similar-set scans 2-3x slower once the stages no
   longer pass malloc's results directly; the values are the same either way. */
#define ALIGNED(p) __builtin_assume_aligned((p), _Alignof(max_align_t))

/* The random tie keys (seed_state, tie_row, tie_key, tentry): knn.h. */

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
   row is aligned (ALIGNED) and readable up to a multiple of LANES (lanes past n are ignored). */
static void row_topw(const float* row, int64_t n, int64_t w, float* out_d, int64_t* out_i) {
    row = ALIGNED(row);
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
    if (w <= 64) {
        /* wider lists (grid candidates: K + 1 > SL): a sorted insertion list, offered only the
           lanes of a block below its last (a new entry has the largest index so far: it goes
           after equal values, and enters a full list only when strictly below its last) */
        float ld[64];
        int64_t li[64], m = 0;
        float worst = INFINITY;
        for (int64_t base = 0; base < n; base += LANES) {
            lanemask msk = VLESS(valid_lanes(base, n), VLOAD(row + base), worst);
            while (msk) {
                int l = __builtin_ctz((unsigned)msk);
                msk &= msk - 1;
                float x = row[base + l];
                if (m == w && !(x < worst)) continue;
                int64_t j = m < w ? m++ : w - 1;
                while (j > 0 && ld[j - 1] > x) { ld[j] = ld[j - 1]; li[j] = li[j - 1]; j--; }
                ld[j] = x; li[j] = base + l;
                if (m == w) worst = ld[w - 1];
            }
        }
        for (int64_t j = 0; j < w; j++) { out_d[j] = j < m ? ld[j] : INFINITY; out_i[j] = j < m ? li[j] : -1; }
        return;
    }
    /* wider still: a heap, offered only the lanes of a block below its top (the others would be
       refused: the same heap) */
    heap_init(out_d, out_i, w);
    for (int64_t base = 0; base < n; base += LANES) {
        lanemask m = VLESS(valid_lanes(base, n), VLOAD(row + base), out_d[0]);
        while (m) {
            int l = __builtin_ctz((unsigned)m);
            m &= m - 1;
            heap_offer(out_d, out_i, w, row[base + l], base + l);
        }
    }
    heap_finish(out_d, out_i, w);
}

/* The key distance of entry i to the key [s, (x0, x1)]: (ds_i + |x0 - Y0_i|) + |x1 - Y1_i| (ds: the
   situation distances to s, Y0, Y1: the weighted actions by column). */
static inline float key_distance(const float* ds, const float* Y0, const float* Y1, float x0, float x1, int64_t i) {
    return (ds[i] + fabsf(x0 - Y0[i])) + fabsf(x1 - Y1[i]);
}

/* Largest n for key_topw's two passes (one bit per block of the first in a 64-bit word; larger
   memories scan in one pass) */
#define TWO_PASS_MAX_ENTRIES (64 * LANES)

/* Canonical top-w, among the entries whose key distance (ds_i + |x0 - Y0_i|) + |x1 - Y1_i| is
   below admit, of the n entries (ds: their situation distances, Y0, Y1: their weighted actions):
   ascending by (distance, index), padded with (+inf, -1). ds, Y0 and Y1 are aligned (ALIGNED) and
   readable up to a multiple of LANES (lanes past n are ignored). few: the bound is tight (few
   entries below it). */
static void key_topw(const float* ds, const float* Y0, const float* Y1, int64_t n, float x0, float x1,
                     int64_t w, float admit, int few, float* out_d, int64_t* out_i) {
    ds = ALIGNED(ds); Y0 = ALIGNED(Y0); Y1 = ALIGNED(Y1);
    vec vx0 = VSET1(x0), vx1 = VSET1(x1);
    if (w <= SL && few && admit < INFINITY && n <= TWO_PASS_MAX_ENTRIES) {
        /* few entries below a tight bound (e.g. the pair's neighbours' in a small memory): first
           every block's lanes below it, without a branch (one per block that holds such an entry
           mispredicts about as often as it is taken), then those entries merged in index order
           (the sorted list's rule) */
        lanemask masks[TWO_PASS_MAX_ENTRIES / LANES];
        uint64_t hit = 0;  /* the blocks with an entry below the bound */
        for (int64_t block = 0, base = 0; base < n; base += LANES, block++) {
            vec v = VADD(VADD(VLOAD(ds + base), VABSDIFF(vx0, VLOAD(Y0 + base))), VABSDIFF(vx1, VLOAD(Y1 + base)));
            lanemask m = VLESS(valid_lanes(base, n), v, admit);
            masks[block] = m;
            hit |= (uint64_t)(m != 0) << block;
        }
        float ld[SL]; int32_t li[SL];
        sl_init(ld, li);
        while (hit) {
            int block = __builtin_ctzll(hit);
            hit &= hit - 1;
            lanemask m = masks[block];
            do {
                int l = __builtin_ctz((unsigned)m);
                m &= m - 1;
                int32_t i = (int32_t)(block * LANES + l);
                sl_offer(ld, li, w, key_distance(ds, Y0, Y1, x0, x1, i), i);
            } while (m);
        }
        sl_finish(ld, li, w, out_d, out_i);
        return;
    }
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
        float v = key_distance(ds, Y0, Y1, x0, x1, i);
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

#if defined(LQ_SIMD_AVX2)
/* Compress-stores with AVX2: COMPRESS8[m] holds the lanes of the bits of m in order, 4 bits
   each; compress8 writes those lanes of x at out (8 int32 written, popcount(m) kept). */
static const uint32_t COMPRESS8[256] = {
    0x00000000u, 0x00000000u, 0x00000001u, 0x00000010u, 0x00000002u, 0x00000020u, 0x00000021u, 0x00000210u,
    0x00000003u, 0x00000030u, 0x00000031u, 0x00000310u, 0x00000032u, 0x00000320u, 0x00000321u, 0x00003210u,
    0x00000004u, 0x00000040u, 0x00000041u, 0x00000410u, 0x00000042u, 0x00000420u, 0x00000421u, 0x00004210u,
    0x00000043u, 0x00000430u, 0x00000431u, 0x00004310u, 0x00000432u, 0x00004320u, 0x00004321u, 0x00043210u,
    0x00000005u, 0x00000050u, 0x00000051u, 0x00000510u, 0x00000052u, 0x00000520u, 0x00000521u, 0x00005210u,
    0x00000053u, 0x00000530u, 0x00000531u, 0x00005310u, 0x00000532u, 0x00005320u, 0x00005321u, 0x00053210u,
    0x00000054u, 0x00000540u, 0x00000541u, 0x00005410u, 0x00000542u, 0x00005420u, 0x00005421u, 0x00054210u,
    0x00000543u, 0x00005430u, 0x00005431u, 0x00054310u, 0x00005432u, 0x00054320u, 0x00054321u, 0x00543210u,
    0x00000006u, 0x00000060u, 0x00000061u, 0x00000610u, 0x00000062u, 0x00000620u, 0x00000621u, 0x00006210u,
    0x00000063u, 0x00000630u, 0x00000631u, 0x00006310u, 0x00000632u, 0x00006320u, 0x00006321u, 0x00063210u,
    0x00000064u, 0x00000640u, 0x00000641u, 0x00006410u, 0x00000642u, 0x00006420u, 0x00006421u, 0x00064210u,
    0x00000643u, 0x00006430u, 0x00006431u, 0x00064310u, 0x00006432u, 0x00064320u, 0x00064321u, 0x00643210u,
    0x00000065u, 0x00000650u, 0x00000651u, 0x00006510u, 0x00000652u, 0x00006520u, 0x00006521u, 0x00065210u,
    0x00000653u, 0x00006530u, 0x00006531u, 0x00065310u, 0x00006532u, 0x00065320u, 0x00065321u, 0x00653210u,
    0x00000654u, 0x00006540u, 0x00006541u, 0x00065410u, 0x00006542u, 0x00065420u, 0x00065421u, 0x00654210u,
    0x00006543u, 0x00065430u, 0x00065431u, 0x00654310u, 0x00065432u, 0x00654320u, 0x00654321u, 0x06543210u,
    0x00000007u, 0x00000070u, 0x00000071u, 0x00000710u, 0x00000072u, 0x00000720u, 0x00000721u, 0x00007210u,
    0x00000073u, 0x00000730u, 0x00000731u, 0x00007310u, 0x00000732u, 0x00007320u, 0x00007321u, 0x00073210u,
    0x00000074u, 0x00000740u, 0x00000741u, 0x00007410u, 0x00000742u, 0x00007420u, 0x00007421u, 0x00074210u,
    0x00000743u, 0x00007430u, 0x00007431u, 0x00074310u, 0x00007432u, 0x00074320u, 0x00074321u, 0x00743210u,
    0x00000075u, 0x00000750u, 0x00000751u, 0x00007510u, 0x00000752u, 0x00007520u, 0x00007521u, 0x00075210u,
    0x00000753u, 0x00007530u, 0x00007531u, 0x00075310u, 0x00007532u, 0x00075320u, 0x00075321u, 0x00753210u,
    0x00000754u, 0x00007540u, 0x00007541u, 0x00075410u, 0x00007542u, 0x00075420u, 0x00075421u, 0x00754210u,
    0x00007543u, 0x00075430u, 0x00075431u, 0x00754310u, 0x00075432u, 0x00754320u, 0x00754321u, 0x07543210u,
    0x00000076u, 0x00000760u, 0x00000761u, 0x00007610u, 0x00000762u, 0x00007620u, 0x00007621u, 0x00076210u,
    0x00000763u, 0x00007630u, 0x00007631u, 0x00076310u, 0x00007632u, 0x00076320u, 0x00076321u, 0x00763210u,
    0x00000764u, 0x00007640u, 0x00007641u, 0x00076410u, 0x00007642u, 0x00076420u, 0x00076421u, 0x00764210u,
    0x00007643u, 0x00076430u, 0x00076431u, 0x00764310u, 0x00076432u, 0x00764320u, 0x00764321u, 0x07643210u,
    0x00000765u, 0x00007650u, 0x00007651u, 0x00076510u, 0x00007652u, 0x00076520u, 0x00076521u, 0x00765210u,
    0x00007653u, 0x00076530u, 0x00076531u, 0x00765310u, 0x00076532u, 0x00765320u, 0x00765321u, 0x07653210u,
    0x00007654u, 0x00076540u, 0x00076541u, 0x00765410u, 0x00076542u, 0x00765420u, 0x00765421u, 0x07654210u,
    0x00076543u, 0x00765430u, 0x00765431u, 0x07654310u, 0x00765432u, 0x07654320u, 0x07654321u, 0x76543210u,
};

static inline int compress8(int32_t* out, __m256i x, unsigned m) {
    const __m256i shift = _mm256_setr_epi32(0, 4, 8, 12, 16, 20, 24, 28);
    __m256i lanes = _mm256_and_si256(_mm256_srlv_epi32(_mm256_set1_epi32((int)COMPRESS8[m]), shift),
                                     _mm256_set1_epi32(15));
    _mm256_storeu_si256((__m256i*)out, _mm256_permutevar8x32_epi32(x, lanes));
    return __builtin_popcount(m);
}
#endif

/* Split the dense row v[0..n) at kth: the entries below it (values and indices) and those equal
   to it (indices), both in index order. */
static void split_at(const float* v, int64_t n, float kth, float* near_d, int64_t* near_i, int64_t* n_near,
                     uint32_t* tied, int64_t* n_tied) {
    int64_t nn = 0, nt = 0, j = 0;
#if defined(LQ_SIMD_AVX2)
    /* whole blocks of 8 (the compress-store writes 8 entries at nt <= j: within tied's n), then
       the scalar loop */
    const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    const __m256 vk = _mm256_set1_ps(kth);
    for (; j + 8 <= n; j += 8) {
        __m256 x = _mm256_loadu_ps(v + j);
        unsigned lt = (unsigned)_mm256_movemask_ps(_mm256_cmp_ps(x, vk, _CMP_LT_OQ));
        unsigned eq = (unsigned)_mm256_movemask_ps(_mm256_cmp_ps(x, vk, _CMP_EQ_OQ));
        while (lt) {
            int l = __builtin_ctz(lt);
            lt &= lt - 1;
            near_d[nn] = v[j + l]; near_i[nn++] = j + l;
        }
        if (eq) nt += compress8((int32_t*)tied + nt, _mm256_add_epi32(lane, _mm256_set1_epi32((int)j)), eq);
    }
    for (; j < n; j++) {
        if (v[j] < kth) { near_d[nn] = v[j]; near_i[nn++] = j; }
        else if (v[j] == kth) tied[nt++] = (uint32_t)j;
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
#if defined(LQ_SIMD_AVX2)
    /* unsigned h < cut as a signed compare of both with the sign bit flipped; whole blocks of 8
       (8 entries written at count <= j: within pass's T), then the scalar loop */
    const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7), flip = _mm256_set1_epi32(INT32_MIN);
    const __m256i vc = _mm256_xor_si256(_mm256_set1_epi32((int)cut), flip);
    for (; j + 8 <= T; j += 8) {
        __m256i x = _mm256_xor_si256(_mm256_loadu_si256((const __m256i*)(h + j)), flip);
        unsigned m = (unsigned)_mm256_movemask_ps(_mm256_castsi256_ps(_mm256_cmpgt_epi32(vc, x)));
        if (m) count += compress8(pass + count, _mm256_add_epi32(lane, _mm256_set1_epi32((int)j)), m);
    }
    for (; j < T; j++) { pass[count] = (int32_t)j; count += h[j] < cut; }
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

/* ------------------------------------------------------------------ aggregation
   lazyq_torch.aggregators over the utilities U of a similar set, as LazyQPolicy computes them
   with torch: aggregation 1 = min, 2 = mean (sum in set order / count, as masked_mean),
   3 = max; plus ORDER_MEAN: the comparator orders equal bounds by the set's mean (the "mean"
   order of lazyq_torch.lazy.rule.compare). The bound of one similar set (k entries, -1
   padding): -inf without a valid entry. */
#define ORDER_MEAN 8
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

/* ------------------------------------------------------------------ the call and its workspace
   The arguments of lq_lazy_sets (see there). */
typedef struct {
    const float* Q; int64_t B, D;                 /* the robots' situations (B, D) */
    const float* P;                               /* the N entries' situations, packed (knn.h) */
    const float* A; const float* Y;               /* weighted actions (N, 2) and by column (2, N) */
    const int64_t* neighbours;                    /* (N, k) or NULL */
    int64_t N, K, k;
    int random_c, random_s;                       /* each search's tie rule: 1 random, 0 index */
    uint32_t ca, cb, sa, sb;                      /* and its seeds */
    int64_t row0;                                 /* the call's first row */
    int64_t* candidates; int64_t* similar;        /* (B, K), (B, K, k) or NULL */
    const float* utilities; int64_t aggregation;  /* (N,) or NULL; 0 none, 1 min, 2 mean, 3 max */
    float* bounds; int64_t* best;                 /* (B, K), (B,) or NULL */
    const float* action_table; float* chosen;     /* (N, 2), (B, 2) or NULL */
    const uint64_t* block_cols;                   /* lq_block_columns of P or NULL */
    const int64_t* given; int64_t n_actions;      /* given candidates (B, K) into A (n_actions, 2);
                                                     NULL: the K nearest entries (A = the entries'
                                                     weighted actions, n_actions = N) */
    int64_t grid;                                 /* 1: the candidates are the K = n_actions rows of A
                                                     (an action grid), in each row's order by the
                                                     candidates' tie rule (all at distance 0) */
} lq_lazy_args;

#define MAX_LEVELS 4
#define LEVEL_NEAR 64

/* Every buffer of a call (workspace_init / workspace_free) and what the stages share. Outputs
   the caller did not ask for (NULL in the arguments) are allocated here, in a.candidates etc. */
typedef struct {
    lq_lazy_args a;
    int64_t wc, ws, wmax;               /* widths: candidates' list (K + 1, at most N), key list, buffers */
    int64_t nblocks, Np;                /* key blocks, entries padded to a multiple of LANES */
    uint32_t hca, hcb, hsa, hsb;        /* the seeds' hash states */
    int prune;                          /* the pruned choice (pruned_choice) */
    int64_t n_ids;                      /* candidate ids: entries (N) or given actions (a.n_actions) */
    int fixed;                          /* candidates given or a grid: not memory entries */
    const uint64_t* cols;               /* block columns (a.block_cols or own_cols), NULL: dense scans */
    const float *Y0, *Y1;               /* the weighted actions by column, padded to Np with zeros (Yp) */
    /* distinct situations: U of them, Qu (U, D); rows of situation u: row_list[row_start[u] ..) */
    int64_t U;
    int64_t *inverse, *first, *row_start, *row_list;
    float* Qu;
    /* the situation distances of 8 situations (8, Np); a situation's canonical top-wc (cd, ci) */
    float *ds8, *cd;
    int64_t* ci;
    /* a situation's pairs (its distinct candidate entries) and their slots (its rows' (b, c)) */
    int64_t *stamp, *pair_of, *pair_entry, *slot_pair, *slot_start, *slot_list;
    /* a key search: its canonical list (sd, si), the dense key distances of a boundary tie (keyd),
       and the tie search's buffers */
    float *sd, *keyd, *list_d;
    int64_t *si, *list_i;
    uint32_t *tied, *hashes, *sel_id;
    uint64_t* sel_key;
    tentry* buf;
    /* fixed candidates: the situation's top-wc as witnesses, by field (their situation
       distances wit_d, weighted actions wit_y0, wit_y1, utilities wit_u; padded to wcp, a
       multiple of LANES, with +inf distances and utilities) */
    int64_t wcp;
    float *wit_d, *wit_y0, *wit_y1, *wit_u;
    float *pair_x0, *pair_x1, *pair_dw;  /* refute_pairs: each pair's action and nearest witness */
    /* the pruned choice: utility levels and each pair's scan, done once */
    int64_t n_levels, *level_count;
    float *level_value, *level_y, *pair_d;
    int64_t* pair_i;
    int32_t* level_list;
    uint8_t* pair_done;
    int8_t* pair_refuted;
    /* per utility level, for the situation being decided (near_fill; level_kds NAN: not yet):
       the LEVEL_NEAR members nearest by situation distance, ascending (near_ds, their weighted
       actions near_y0, near_y1, padded with +inf / 0 to a multiple of 8), the situation
       distance below which every member is among them (level_cut), and the k-th smallest
       (level_kds), a lower bound of the members' k-th key distance */
    float level_kds[MAX_LEVELS], level_cut[MAX_LEVELS];
    int64_t level_near[MAX_LEVELS];
    float near_ds[MAX_LEVELS][LEVEL_NEAR], near_y0[MAX_LEVELS][LEVEL_NEAR], near_y1[MAX_LEVELS][LEVEL_NEAR];
    /* owned */
    float* Yp;
    uint64_t* own_cols;
    int64_t *own_candidates, *own_similar, *own_best;
    float* own_bounds;
} lq_workspace;

#define WS_ALLOC(p, type, count) \
    do { if (!((p) = (type*)malloc(sizeof(type) * ((count) > 0 ? (count) : 1)))) return -1; } while (0)

static void workspace_free(lq_workspace* w) {
    free(w->inverse); free(w->first); free(w->row_start); free(w->row_list); free(w->Qu);
    free(w->ds8); free(w->cd); free(w->ci);
    free(w->stamp); free(w->pair_of); free(w->pair_entry); free(w->slot_pair); free(w->slot_start); free(w->slot_list);
    free(w->sd); free(w->keyd); free(w->list_d); free(w->si); free(w->list_i);
    free(w->tied); free(w->hashes); free(w->sel_id); free(w->sel_key); free(w->buf);
    free(w->wit_d); free(w->wit_y0); free(w->wit_y1); free(w->wit_u);
    free(w->pair_x0); free(w->pair_x1); free(w->pair_dw);
    free(w->level_count); free(w->level_value); free(w->level_y); free(w->pair_d); free(w->pair_i);
    free(w->level_list); free(w->pair_done); free(w->pair_refuted);
    free(w->Yp); free(w->own_cols);
    free(w->own_candidates); free(w->own_similar); free(w->own_best); free(w->own_bounds);
}

/* Returns 0, or -1 without memory (then workspace_free still frees what was allocated). */
static int workspace_init(lq_workspace* w, const lq_lazy_args* args) {
    *w = (lq_workspace){0};
    w->a = *args;
    lq_lazy_args* a = &w->a;
    int64_t B = a->B, N = a->N, K = a->K, k = a->k;
    w->wc = K + 1 < N ? K + 1 : N; w->ws = k + 1; w->wmax = K > k ? K : k;
    w->nblocks = (N + LANES - 1) / LANES; w->Np = w->nblocks * LANES;
    w->hca = seed_state(a->ca); w->hcb = seed_state(a->cb); w->hsa = seed_state(a->sa); w->hsb = seed_state(a->sb);
    /* The decision alone with the min aggregation (no sets or bounds asked for): candidates
       whose bound cannot beat the best so far are not searched (bound_refuted). */
    w->prune = a->aggregation == 1 && a->chosen && a->utilities && !a->similar && !a->bounds && N > k && k <= 64;
    w->fixed = a->given != NULL || a->grid;
    if (w->fixed) {
        a->neighbours = NULL;  /* they bound memory entries' keys, not these */
        /* The situation's top-wc are then no candidates, only the witnesses and bounds of the
           key searches (any number of nearest entries gives exact results): SL of them, the
           vector sorted list's width, at least k + 1. */
        int64_t width = k + 1 > SL ? k + 1 : SL;
        w->wc = width < N ? width : N;
    }
    w->n_ids = w->fixed && a->n_actions > N ? a->n_actions : N;
    int64_t Np = w->Np, ws = w->ws, wc = w->wc, wmax = w->wmax;
    if (!a->candidates) { WS_ALLOC(w->own_candidates, int64_t, B * K); a->candidates = w->own_candidates; }
    if (!a->similar) { WS_ALLOC(w->own_similar, int64_t, B * K * k); a->similar = w->own_similar; }
    if (a->aggregation && !a->bounds) { WS_ALLOC(w->own_bounds, float, B * K); a->bounds = w->own_bounds; }
    if (a->aggregation && !a->best) { WS_ALLOC(w->own_best, int64_t, B); a->best = w->own_best; }
    if (w->prune) {
        WS_ALLOC(w->level_count, int64_t, MAX_LEVELS); WS_ALLOC(w->level_value, float, MAX_LEVELS);
        WS_ALLOC(w->level_list, int32_t, MAX_LEVELS * Np); WS_ALLOC(w->level_y, float, 2 * MAX_LEVELS * Np);
        WS_ALLOC(w->pair_done, uint8_t, B * K); WS_ALLOC(w->pair_d, float, B * K * ws);
        WS_ALLOC(w->pair_i, int64_t, B * K * ws); WS_ALLOC(w->pair_refuted, int8_t, B * K * MAX_LEVELS);
    }
    WS_ALLOC(w->inverse, int64_t, B); WS_ALLOC(w->first, int64_t, B);
    WS_ALLOC(w->row_start, int64_t, B + 1); WS_ALLOC(w->row_list, int64_t, B); WS_ALLOC(w->Qu, float, B * a->D);
    WS_ALLOC(w->ds8, float, 8 * Np); WS_ALLOC(w->Yp, float, 2 * Np);
    WS_ALLOC(w->list_d, float, N); WS_ALLOC(w->list_i, int64_t, N);
    WS_ALLOC(w->tied, uint32_t, N); WS_ALLOC(w->hashes, uint32_t, 2 * N);
    WS_ALLOC(w->keyd, float, N); WS_ALLOC(w->stamp, int64_t, w->n_ids); WS_ALLOC(w->pair_of, int64_t, w->n_ids);
    WS_ALLOC(w->cd, float, wc); WS_ALLOC(w->ci, int64_t, wc); WS_ALLOC(w->sd, float, ws); WS_ALLOC(w->si, int64_t, ws);
    w->wcp = (wc + LANES - 1) / LANES * LANES;
    if (w->fixed) {
        WS_ALLOC(w->wit_d, float, w->wcp); WS_ALLOC(w->wit_y0, float, w->wcp);
        WS_ALLOC(w->wit_y1, float, w->wcp); WS_ALLOC(w->wit_u, float, w->wcp);
        WS_ALLOC(w->pair_x0, float, B * K + LANES); WS_ALLOC(w->pair_x1, float, B * K + LANES);
        WS_ALLOC(w->pair_dw, float, B * K + LANES);
    }
    WS_ALLOC(w->buf, tentry, wmax + 1); WS_ALLOC(w->sel_key, uint64_t, wmax + 1); WS_ALLOC(w->sel_id, uint32_t, wmax + 1);
    WS_ALLOC(w->pair_entry, int64_t, B * K); WS_ALLOC(w->slot_pair, int64_t, B * K);
    WS_ALLOC(w->slot_start, int64_t, B * K + 1); WS_ALLOC(w->slot_list, int64_t, B * K);
    w->cols = a->block_cols;
    if (!w->cols && a->D <= 64) {
        WS_ALLOC(w->own_cols, uint64_t, w->nblocks);
        lq_block_columns(a->P, a->D, w->nblocks, w->own_cols);
        w->cols = w->own_cols;
    }
    for (int64_t i = 0; i < 2 * Np; i++) w->Yp[i] = 0.0f;
    memcpy(w->Yp, a->Y, sizeof(float) * N); memcpy(w->Yp + Np, a->Y + N, sizeof(float) * N);
    w->Y0 = w->Yp; w->Y1 = w->Yp + Np;
    return 0;
}

#undef WS_ALLOC

/* ------------------------------------------------------------------ key searches of a pair
   A pair: a situation s (distances ds to the entries) and a candidate entry e, whose key is
   [s, y_e]. */

/* A bound of the k-th key distance of [s, (x0, x1)]: the k-th smallest key distance among the
   situation's canonical top-wc entries (k of them are within it); +inf with fewer than k. Fixed
   candidates only (it reads the witnesses of candidates_of). */
static float nearest_kth(const lq_workspace* w, float x0, float x1) {
    int64_t k = w->a.k, wcp = w->wcp, n = 0;
    float kept[64], v16[LANES];
    if (k > 64) return INFINITY;
    vec vx0 = VSET1(x0), vx1 = VSET1(x1);
    for (int64_t j = 0; j < wcp; j++) {
        if (j % LANES == 0)
            VSTORE(v16, VADD(VADD(VLOAD(w->wit_d + j), VABSDIFF(vx0, VLOAD(w->wit_y0 + j))),
                             VABSDIFF(vx1, VLOAD(w->wit_y1 + j))));
        float v = v16[j % LANES];
        if (!(v < INFINITY)) continue;  /* padding */
        if (n == k && !(v < kept[k - 1])) continue;
        int64_t pos = n < k ? n++ : k - 1;
        while (pos > 0 && kept[pos - 1] > v) { kept[pos] = kept[pos - 1]; pos--; }
        kept[pos] = v;
    }
    return n == k ? kept[k - 1] : INFINITY;
}

/* The canonical top-ws (sd, si) of the key [s, y_e], given the situation's canonical top-wc
   (w->cd, w->ci): only entries below a bound of the k-th distance are admitted (the largest key
   distance of e's precomputed near entries), and when that bound is below the situation's
   (K+1)-th distance only the wc candidates are checked. */
static void pair_scan(const lq_workspace* w, const float* ds, int64_t e, float* sd, int64_t* si) {
    const int64_t* neighbours = w->a.neighbours;
    const float *Y0 = w->Y0, *Y1 = w->Y1, *cd = w->cd;
    const int64_t* ci = w->ci;
    int64_t N = w->a.N, k = w->a.k, ws = w->ws, wc = w->wc;
    float x0 = w->a.A[2 * e], x1 = w->a.A[2 * e + 1];
    /* k entries at key distances <= bound: the k-th distance is at most bound */
    float bound = neighbours ? -INFINITY : INFINITY;
    for (int64_t j = 0; neighbours && j < k; j++) {
        int64_t i = neighbours[e * k + j];
        if (i < 0) { bound = INFINITY; break; }
        float v = key_distance(ds, Y0, Y1, x0, x1, i);
        if (v > bound) bound = v;
    }
    if (!neighbours && w->fixed) bound = nearest_kth(w, x0, x1);
    float admit = isfinite(bound) ? nextafterf(bound, INFINITY) : INFINITY;
    if (wc == N || admit <= cd[wc - 1]) {
        /* Every entry outside the situation's canonical top-wc has a situation distance
           >= cd[wc - 1] >= admit, hence a key distance >= admit: only those wc entries
           can enter (with k = 1 the bound is the candidate's own distance: the usual case). */
        for (int64_t j = 0; j < ws; j++) { sd[j] = INFINITY; si[j] = -1; }
        for (int64_t j = 0; j < wc; j++) {
            int64_t i = ci[j];
            if (i < 0) continue;
            float v = key_distance(ds, Y0, Y1, x0, x1, i);
            if (v < admit) canonical_offer(sd, si, ws, v, i);
        }
    } else {
        key_topw(ds, Y0, Y1, N, x0, x1, ws, admit, neighbours != NULL, sd, si);
    }
}

/* A key search's tie state from its canonical list (sd, si); on a boundary tie, its pool: the key
   distances of every entry to [s, y_e] (w->keyd). */
static void pair_ties(tie_search* ks, const lq_workspace* w, const float* ds, int64_t e, const float* sd,
                      const int64_t* si) {
    int64_t N = w->a.N;
    tie_search_init(ks, sd, si, w->ws < N ? w->ws : N, w->a.k, w->list_d, w->list_i, w->tied, w->hashes, w->sel_key,
                    w->sel_id);
    if (ks->boundary) {
        float x0 = w->a.A[2 * e], x1 = w->a.A[2 * e + 1], *keyd = w->keyd;
        const float *Y0 = w->Y0, *Y1 = w->Y1;
        for (int64_t i = 0; i < N; i++) keyd[i] = key_distance(ds, Y0, Y1, x0, x1, i);
        ks->pool_d = keyd; ks->n_pool = N;
    }
}

/* The similar set (k entries) of row b's candidate c, from its pair's tie state ks (pair_ties). */
static void similar_set(const lq_workspace* w, tie_search* ks, int64_t b, int64_t c) {
    int64_t K = w->a.K, slot = b * K + c;
    tie_search_row(ks, tie_row_of(w->a.random_s, w->hsa, w->hsb, (uint64_t)(w->a.row0 * K + slot)), w->buf,
                   w->a.similar + slot * w->a.k);
}

/* ------------------------------------------------------------------ pruning (min aggregation)
   The index of the utility level vstar: the g entries of utility > vstar (their indices at
   level_list + level Np, their weighted actions at level_y + 2 level Np and + (2 level + 1) Np,
   zero padded to Np), made on first use; -1 when MAX_LEVELS levels are in use. */
static int64_t utility_level(lq_workspace* w, float vstar) {
    const float *U = w->a.utilities, *Y0 = w->Y0, *Y1 = w->Y1;
    int64_t N = w->a.N, Np = w->Np;
    for (int64_t level = 0; level < w->n_levels; level++) if (w->level_value[level] == vstar) return level;
    if (w->n_levels == MAX_LEVELS) return -1;
    int64_t level = w->n_levels++, g = 0;
    int32_t* gl = w->level_list + level * Np;
    float *gy0 = w->level_y + 2 * level * Np, *gy1 = gy0 + Np;
    for (int64_t i = 0; i < N; i++)
        if (U[i] > vstar) { gy0[g] = Y0[i]; gy1[g] = Y1[i]; gl[g++] = (int32_t)i; }
    for (int64_t q = g; q < Np; q++) { gy0[q] = 0.0f; gy1[q] = 0.0f; gl[q] = 0; }
    w->level_value[level] = vstar; w->level_count[level] = g;
    return level;
}

/* Whether candidate entry e's bound (the least utility of its k nearest keys) is certainly
   <= vstar, without its scan. G = the g entries of utility > vstar (utility level `level`: gl,
   their weighted actions gy0, gy1, each padded to a multiple of LANES); the bound exceeds vstar
   only if all k nearest keys are in G: impossible when g < k, or when an entry outside G (e
   itself, or one of its precomputed near entries; for fixed candidates, one of the situation's
   nearest entries: refute_pairs) is strictly nearer than the k-th nearest
   member of G, i.e. when fewer than k members of G are within the distance dw of the nearest
   such witness (a witness nearer than the k-th member comes before it in any tie order). */
static void near_fill(lq_workspace* w, const float* ds, int64_t level, const int32_t* gl, const float* gy0,
                      const float* gy1, int64_t g) {
    int64_t m = g < LEVEL_NEAR ? g : LEVEL_NEAR, k = w->a.k;
    float *nd = w->near_ds[level], *n0 = w->near_y0[level], *n1 = w->near_y1[level];
    if (g <= LEVEL_NEAR) {  /* every member, in member order; the k-th smallest by a sorted list */
        float kept[LEVEL_NEAR];
        int64_t n = 0;
        for (int64_t q = 0; q < g; q++) {
            float v = nd[q] = ds[gl[q]];
            n0[q] = gy0[q]; n1[q] = gy1[q];
            if (n == k && !(v < kept[k - 1])) continue;
            int64_t pos = n < k ? n++ : k - 1;
            while (pos > 0 && kept[pos - 1] > v) { kept[pos] = kept[pos - 1]; pos--; }
            kept[pos] = v;
        }
        w->level_cut[level] = INFINITY;
        w->level_kds[level] = n == k ? kept[k - 1] : INFINITY;
    } else {  /* the LEVEL_NEAR nearest, ascending */
        float hd[LEVEL_NEAR];
        int64_t hi[LEVEL_NEAR];
        heap_init(hd, hi, m);
        for (int64_t q = 0; q < g; q++) heap_offer(hd, hi, m, ds[gl[q]], q);
        heap_finish(hd, hi, m);
        for (int64_t j = 0; j < m; j++) { nd[j] = hd[j]; n0[j] = gy0[hi[j]]; n1[j] = gy1[hi[j]]; }
        w->level_cut[level] = hd[m - 1];  /* a member left out has ds >= hd[m - 1] */
        w->level_kds[level] = hd[k - 1];
    }
    for (int64_t j = m; j < LEVEL_NEAR; j++) { nd[j] = INFINITY; n0[j] = 0.0f; n1[j] = 0.0f; }
    w->level_near[level] = m;
}

/* Whether fewer than k members of utility level `level` (see bound_refuted) are within dw of the key
   [s, (x0, x1)] (dw: the nearest witness' key distance; ds: the situation distances). */
static int refuted_within(lq_workspace* w, const float* ds, float x0, float x1, float dw, int64_t level) {
    int64_t k = w->a.k, Np = w->Np, g = w->level_count[level];
    const int32_t* gl = ALIGNED(w->level_list + level * Np);
    const float *gy0 = ALIGNED(w->level_y + 2 * level * Np), *gy1 = ALIGNED(gy0 + Np);
    ds = ALIGNED(ds);
    if (!(dw < INFINITY)) return 0;
    /* A member's key distance is at least its situation distance (a float sum of non-negative
       terms): with fewer than k members at ds <= dw, fewer than k keys are within dw; and when
       dw is below the cut, the members within dw are all in the near list (ascending ds). */
    if (isnan(w->level_kds[level])) near_fill(w, ds, level, gl, gy0, gy1, g);
    if (dw < w->level_kds[level]) return 1;
    int64_t within = 0;
    if (dw < w->level_cut[level]) {
        const float *nd = w->near_ds[level], *n0 = w->near_y0[level], *n1 = w->near_y1[level];
        /* ascending when the list is a part of the members: stop past dw */
        int sorted = w->level_cut[level] < INFINITY;
        vec vx0 = VSET1(x0), vx1 = VSET1(x1);
        for (int64_t q = 0; q < w->level_near[level] && (!sorted || nd[q] <= dw); q += LANES) {
            vec v = VADD(VADD(VLOAD(nd + q), VABSDIFF(vx0, VLOAD(n0 + q))), VABSDIFF(vx1, VLOAD(n1 + q)));
            within += __builtin_popcount((unsigned)VLESS_EQ((lanemask)0xFFFF, v, dw));
            if (within >= k) return 0;
        }
        return 1;
    }
    /* gl, gy0, gy1 are padded to a multiple of LANES (indices 0): whole blocks */
    vec vx0 = VSET1(x0), vx1 = VSET1(x1);
    for (int64_t q = 0; q < g; q += LANES) {
        float d[LANES];
        for (int l = 0; l < LANES; l++) d[l] = ds[gl[q + l]];
        vec v = VADD(VADD(VLOAD(d), VABSDIFF(vx0, VLOAD(gy0 + q))), VABSDIFF(vx1, VLOAD(gy1 + q)));
        within += __builtin_popcount((unsigned)VLESS_EQ(valid_lanes(q, g), v, dw));
        if (within >= k) return 0;
    }
    return 1;
}

/* The refutation above for a memory entry e as candidate (its witnesses: e and its neighbours). */
static int bound_refuted(lq_workspace* w, const float* ds, int64_t e, float vstar, int64_t level) {
    const float *U = w->a.utilities, *Y0 = w->Y0, *Y1 = w->Y1;
    const int64_t* neighbours = w->a.neighbours;
    int64_t k = w->a.k;
    ds = ALIGNED(ds);
    if (w->level_count[level] < k) return 1;
    float x0 = w->a.A[2 * e], x1 = w->a.A[2 * e + 1];
    float dw = U[e] > vstar ? INFINITY : ds[e];  /* e's own key distance: ds[e] + 0 + 0 */
    for (int64_t j = 0; neighbours && j < k; j++) {
        int64_t i = neighbours[e * k + j];
        if (i < 0 || U[i] > vstar) continue;
        float v = key_distance(ds, Y0, Y1, x0, x1, i);
        if (v < dw) dw = v;
    }
    return refuted_within(w, ds, x0, x1, dw, level);
}

/* Fixed candidates: bound_refuted of every pair of the situation at utility level `level` (vstar)
   at once, into w->pair_refuted. The witnesses are the same for every pair (the situation's
   nearest entries): the nearest one's key distance dw of each pair is taken LANES pairs at a
   time, the same minimum of the same sums as bound_refuted's. */
static void refute_pairs(lq_workspace* w, const float* ds, int64_t n_pairs, float vstar, int64_t level) {
    const float* A = w->a.A;
    int64_t np = (n_pairs + LANES - 1) / LANES * LANES;
    int8_t* known = w->pair_refuted + level;
    if (w->level_count[level] < w->a.k) {
        for (int64_t p = 0; p < n_pairs; p++) known[p * MAX_LEVELS] = 1;
        return;
    }
    float *px0 = w->pair_x0, *px1 = w->pair_x1, *dw = w->pair_dw;
    for (int64_t p = 0; p < np; p++) {
        int64_t e = w->pair_entry[p < n_pairs ? p : 0];
        px0[p] = A[2 * e]; px1[p] = A[2 * e + 1];
    }
    const float *wd = w->wit_d, *w0 = w->wit_y0, *w1 = w->wit_y1, *wu = w->wit_u;
    for (int64_t p0 = 0; p0 < np; p0 += LANES) {
        vec x0 = VLOAD(px0 + p0), x1 = VLOAD(px1 + p0), d = VSET1(INFINITY);
        for (int64_t j = 0; j < w->wcp; j++) {
            if (!(wu[j] <= vstar)) continue;  /* a member of the level (or padding): no witness */
            d = VMIN(d, VADD(VADD(VSET1(wd[j]), VABSDIFF(x0, VSET1(w0[j]))), VABSDIFF(x1, VSET1(w1[j]))));
        }
        VSTORE(dw + p0, d);
    }
    for (int64_t p = 0; p < n_pairs; p++) known[p * MAX_LEVELS] = (int8_t)refuted_within(w, ds, px0[p], px1[p], dw[p], level);
}

/* ------------------------------------------------------------------ stages */

/* The distinct situations (robots with bit-equal situations share everything but their tie
   keys): Qu, and the rows of each (CSR: row_start, row_list). Returns 0, or -1 without memory. */
static int distinct_situations(lq_workspace* w) {
    const float* Q = w->a.Q;
    int64_t B = w->a.B, D = w->a.D;
    int64_t *inverse = w->inverse, *first = w->first, *row_start = w->row_start, *row_list = w->row_list;
    int64_t *stamp = w->stamp, U = lq_unique_rows(Q, B, D, inverse, first);
    w->U = U;
    if (U < 0) return -1;
    for (int64_t u = 0; u < U; u++) memcpy(w->Qu + u * D, Q + first[u] * D, sizeof(float) * D);
    for (int64_t u = 0; u <= U; u++) row_start[u] = 0;
    for (int64_t b = 0; b < B; b++) row_start[inverse[b] + 1]++;
    for (int64_t u = 0; u < U; u++) row_start[u + 1] += row_start[u];
    for (int64_t u = 0; u < U; u++) first[u] = row_start[u];
    for (int64_t b = 0; b < B; b++) row_list[first[inverse[b]]++] = b;
    for (int64_t i = 0; i < w->n_ids; i++) stamp[i] = -1;
    return 0;
}

/* The dense situation distances of the G (<= 8) distinct situations g0 .. g0 + G - 1: w->ds8
   (G, Np), lanes N .. Np - 1 the distances to the zero padding. */
static void situation_distances(lq_workspace* w, int64_t g0, int64_t G) {
    int64_t D = w->a.D, Np = w->Np, nblocks = w->nblocks;
    const float *P = w->a.P, *Qg = w->Qu + g0 * D;
    float* ds8 = ALIGNED(w->ds8);
    /* dense_scan with the block columns skips the components zero in every one of the G
       situations and a block; where there are none (e.g. blurred rings:
       lazyq_torch.lazy.transforms.smooth_rings) it takes no columns: the same values without
       the per-block column test */
    int dense = 1;
    for (int64_t j = 0; j < D && dense; j++) {
        int zero = 1;
        for (int64_t g = 0; g < G && zero; g++) zero = Qg[g * D + j] == 0.0f;
        dense = !zero;
    }
    const uint64_t* cols = dense ? NULL : w->cols;
    if (G == 8) dense_scan(8, Qg, D, P, Np, 0, nblocks, cols, ds8);
    else for (int64_t g = 0; g < G; g++) dense_scan(1, Qg + g * D, D, P, Np, 0, nblocks, cols, ds8 + g * Np);
}

/* Fixed candidates: the situation's top-wc (w->ci) by field, for nearest_kth and refute_pairs. */
static void witnesses(lq_workspace* w, const float* ds) {
    const float* U = w->a.utilities;
    for (int64_t j = 0; j < w->wcp; j++) {
        int64_t i = j < w->wc ? w->ci[j] : -1;
        w->wit_d[j] = i < 0 ? INFINITY : ds[i];
        w->wit_y0[j] = i < 0 ? 0.0f : w->Y0[i];
        w->wit_y1[j] = i < 0 ? 0.0f : w->Y1[i];
        w->wit_u[j] = i < 0 || !U ? INFINITY : U[i];
    }
}

/* The candidates of the rows of situation u (distances ds): its canonical top-wc (w->cd, w->ci),
   then each row's K by the candidates' tie rule. */
static void candidates_of(lq_workspace* w, int64_t u, const float* ds) {
    int64_t N = w->a.N, K = w->a.K, row0 = w->a.row0, r0 = w->row_start[u], r1 = w->row_start[u + 1];
    int64_t *candidates = w->a.candidates, *row_list = w->row_list;
    int random = w->a.random_c;
    uint32_t ha = w->hca, hb = w->hcb;
    tentry* buf = w->buf;
    row_topw(ds, N, w->wc, w->cd, w->ci);
    if (w->fixed) witnesses(w, ds);
    if (w->a.given) {  /* the caller's candidates (their order drawn with the candidates' tie rule) */
        for (int64_t r = r0; r < r1; r++) memcpy(candidates + row_list[r] * K, w->a.given + row_list[r] * K,
                                                 sizeof(int64_t) * K);
        return;
    }
    if (w->a.grid) {  /* the K grid rows, each row's order by (key, index): all are at distance 0 */
        uint64_t* sorted = w->sel_key;
        for (int64_t r = r0; r < r1; r++) {
            int64_t b = row_list[r];
            int64_t* out = candidates + b * K;
            if (!random) {  /* every key 0: index order */
                for (int64_t g = 0; g < K; g++) out[g] = g;
                continue;
            }
            tie_row t = tie_row_of(random, ha, hb, (uint64_t)(row0 + b));
            /* by the keys' high halves alone (tie_key): mix32 is a bijection, so they differ for
               distinct rows and order them as their whole keys do; one integer each */
            for (int64_t g = 0; g < K; g++) {
                uint64_t x = (uint64_t)mix32(t.a ^ (uint32_t)g) << 32 | (uint64_t)g;
                int64_t j = g;
                while (j > 0 && sorted[j - 1] > x) { sorted[j] = sorted[j - 1]; j--; }
                sorted[j] = x;
            }
            for (int64_t g = 0; g < K; g++) out[g] = (int64_t)(uint32_t)sorted[g];
        }
        return;
    }
    tie_search cs;
    tie_search_init(&cs, w->cd, w->ci, w->wc, K, w->list_d, w->list_i, w->tied, w->hashes, w->sel_key, w->sel_id);
    cs.pool_d = ds; cs.n_pool = N;
    for (int64_t r = r0; r < r1; r++) {
        int64_t b = row_list[r];
        tie_search_row(&cs, tie_row_of(random, ha, hb, (uint64_t)(row0 + b)), buf, candidates + b * K);
    }
}

/* The pairs of situation u: its distinct candidate entries (a padded candidate counts as entry
   0), numbered in order of first appearance (pair_entry), and the pair of each local slot
   (r - row_start[u]) K + c (slot_pair). Returns the number of pairs. */
static int64_t pair_table(lq_workspace* w, int64_t u) {
    int64_t K = w->a.K, n_pairs = 0, r0 = w->row_start[u], r1 = w->row_start[u + 1];
    const int64_t *candidates = w->a.candidates, *row_list = w->row_list;
    int64_t *stamp = w->stamp, *pair_of = w->pair_of, *pair_entry = w->pair_entry, *slot_pair = w->slot_pair;
    for (int64_t r = r0; r < r1; r++) {
        int64_t b = row_list[r];
        for (int64_t c = 0; c < K; c++) {
            int64_t e = candidates[b * K + c];
            if (e < 0) e = 0;
            if (stamp[e] != u) { stamp[e] = u; pair_of[e] = n_pairs; pair_entry[n_pairs++] = e; }
            slot_pair[(r - r0) * K + c] = pair_of[e];
        }
    }
    return n_pairs;
}

/* Every similar set of situation u: one scan and one tie state per pair, then the sets of its
   slots (each by its own tie keys). */
static void scan_pairs(lq_workspace* w, int64_t u, const float* ds, int64_t n_pairs) {
    int64_t K = w->a.K, r0 = w->row_start[u];
    int64_t *slot_start = w->slot_start, *slot_list = w->slot_list, *slot_pair = w->slot_pair;
    const int64_t *row_list = w->row_list, *pair_entry = w->pair_entry;
    /* slots of each pair (CSR over the local slots (r - row_start[u]) K + c) */
    int64_t n_slots = (w->row_start[u + 1] - r0) * K;
    for (int64_t p = 0; p <= n_pairs; p++) slot_start[p] = 0;
    for (int64_t s = 0; s < n_slots; s++) slot_start[slot_pair[s] + 1]++;
    for (int64_t p = 0; p < n_pairs; p++) slot_start[p + 1] += slot_start[p];
    for (int64_t s = 0; s < n_slots; s++) slot_list[slot_start[slot_pair[s]]++] = s;
    for (int64_t p = n_pairs; p > 0; p--) slot_start[p] = slot_start[p - 1];
    slot_start[0] = 0;
    for (int64_t p = 0; p < n_pairs; p++) {
        int64_t e = pair_entry[p];
        pair_scan(w, ds, e, w->sd, w->si);
        tie_search ks;
        pair_ties(&ks, w, ds, e, w->sd, w->si);
        for (int64_t q = slot_start[p]; q < slot_start[p + 1]; q++) {
            int64_t local = slot_list[q], b = row_list[r0 + local / K], c = local % K;
            similar_set(w, &ks, b, c);
        }
    }
}

/* The bounds of the rows of situation u and the action comparator: -inf for a set without a
   valid entry and for a padded candidate; best = the first candidate of the greatest bound. */
static void aggregate(lq_workspace* w, int64_t u) {
    int64_t K = w->a.K, k = w->a.k, r0 = w->row_start[u], r1 = w->row_start[u + 1];
    int64_t aggregation = w->a.aggregation & ~(int64_t)ORDER_MEAN, by_mean = (w->a.aggregation & ORDER_MEAN) != 0;
    const int64_t *candidates = w->a.candidates, *similar = w->a.similar, *row_list = w->row_list;
    const float* U = w->a.utilities;
    float* bounds = w->a.bounds;
    int64_t* best = w->a.best;
    for (int64_t r = r0; r < r1; r++) {
        int64_t b = row_list[r], choice = 0;
        float choice_mean = -INFINITY;
        for (int64_t c = 0; c < K; c++) {
            const int64_t* set = similar + (b * K + c) * k;
            float value = candidates[b * K + c] >= 0 ? set_bound(set, k, U, aggregation) : -INFINITY;
            bounds[b * K + c] = value;
            if (!by_mean) {
                if (value > bounds[b * K + choice]) choice = c;
                continue;
            }
            /* the first candidate of the greatest (bound, mean), lexicographically */
            float mean = set_bound(set, k, U, 2);
            if (c == 0 || value > bounds[b * K + choice] || (value == bounds[b * K + choice] && mean > choice_mean)) {
                choice = c; choice_mean = mean;
            }
        }
        best[b] = choice;
    }
}

/* The min aggregation's choice for the rows of situation u, row by row, candidates in order: a
   candidate is searched only when its bound could beat the best so far (bound_refuted); its
   pair's scan is done once. The same best as scan_pairs then aggregate. */
static void pruned_choice(lq_workspace* w, int64_t u, const float* ds, int64_t n_pairs) {
    const lq_lazy_args* a = &w->a;
    int64_t K = a->K, N = a->N, ws = w->ws;
    memset(w->pair_done, 0, (size_t)n_pairs);
    memset(w->pair_refuted, -1, (size_t)(n_pairs * MAX_LEVELS));
    for (int64_t level = 0; level < MAX_LEVELS; level++) w->level_kds[level] = NAN;  /* near_fill anew */
    for (int64_t r = w->row_start[u]; r < w->row_start[u + 1]; r++) {
        int64_t b = w->row_list[r], choice = 0;
        float vstar = -INFINITY;
        for (int64_t c = 0; c < K; c++) {
            int64_t e = a->candidates[b * K + c];
            if (e < 0) continue;  /* padding: -inf, never above the best */
            int64_t p = w->pair_of[e];
            if (c > 0 && vstar > -INFINITY) {
                int64_t level = utility_level(w, vstar);
                if (level >= 0 && w->level_count[level] * 4 <= N) {
                    int8_t* known = w->pair_refuted + p * MAX_LEVELS + level;
                    if (*known < 0) {
                        if (w->fixed) refute_pairs(w, ds, n_pairs, vstar, level);  /* every pair's at once */
                        else *known = (int8_t)bound_refuted(w, ds, e, vstar, level);
                    }
                    if (*known) continue;
                }
            }
            float* sd = w->pair_d + p * ws;
            int64_t* si = w->pair_i + p * ws;
            if (!w->pair_done[p]) {
                pair_scan(w, ds, e, sd, si);
                w->pair_done[p] = 1;
            }
            tie_search ks;
            pair_ties(&ks, w, ds, e, sd, si);
            similar_set(w, &ks, b, c);
            float value = set_bound(a->similar + (b * K + c) * a->k, a->k, a->utilities, 1);
            if (value > vstar) { choice = c; vstar = value; }  /* the first greatest bound */
        }
        a->best[b] = choice;
    }
}

/* The chosen candidate's action (the first candidate when none is valid): chosen (B, 2). */
static void gather_chosen(const lq_workspace* w) {
    int64_t B = w->a.B, K = w->a.K;
    const int64_t *candidates = w->a.candidates, *best = w->a.best;
    const float* table = w->a.action_table;
    float* chosen = w->a.chosen;
    for (int64_t b = 0; b < B; b++) {
        int64_t e = candidates[b * K + best[b]];
        e = e < 0 ? 0 : e;
        chosen[2 * b] = table[2 * e]; chosen[2 * b + 1] = table[2 * e + 1];
    }
}

/* ------------------------------------------------------------------ the decision
   The two searches of a lazy-Q decision (docs/design.md §4) for robots Q (B, D), rows row0 .. row0 + B - 1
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
static int64_t lazy_sets(const lq_lazy_args* args) {
    if (args->B <= 0) return 0;
    for (int64_t i = 0; i < args->B * args->D; i++) if (!isfinite(args->Q[i])) return -2;
    lq_workspace w;
    int64_t status = -1;
    if (workspace_init(&w, args) == 0 && distinct_situations(&w) == 0) {
        for (int64_t g0 = 0; g0 < w.U; g0 += 8) {
            int64_t G = w.U - g0 < 8 ? w.U - g0 : 8;
            situation_distances(&w, g0, G);
            for (int64_t g = 0; g < G; g++) {
                int64_t u = g0 + g;
                const float* ds = w.ds8 + g * w.Np;
                candidates_of(&w, u, ds);
                int64_t n_pairs = pair_table(&w, u);
                if (w.prune) {
                    pruned_choice(&w, u, ds, n_pairs);
                } else {
                    scan_pairs(&w, u, ds, n_pairs);
                    if (w.a.aggregation) aggregate(&w, u);
                }
            }
        }
        if (w.a.aggregation && w.a.chosen) gather_chosen(&w);
        status = 0;
    }
    workspace_free(&w);
    return status;
}

/* The exported call: lazy_sets with its arguments one by one (the ctypes signature of
   lazyq_torch.lazy.kernel). */
int64_t lq_lazy_sets(const float* Q, int64_t B, int64_t D, const float* P, const float* A, const float* Y,
                     const int64_t* neighbours, int64_t N, int64_t K, int64_t k, int64_t random_c, uint32_t ca, uint32_t cb,
                     int64_t random_s, uint32_t sa, uint32_t sb, int64_t row0,
                     int64_t* candidates, int64_t* similar, const float* utilities, int64_t aggregation,
                     float* bounds, int64_t* best, const float* action_table, float* chosen,
                     const uint64_t* block_cols, const int64_t* given, int64_t n_actions, int64_t grid) {
    lq_lazy_args args = {
        .Q = Q, .B = B, .D = D, .P = P, .A = A, .Y = Y, .neighbours = neighbours, .N = N, .K = K, .k = k,
        .random_c = (int)random_c, .random_s = (int)random_s, .ca = ca, .cb = cb, .sa = sa, .sb = sb, .row0 = row0,
        .candidates = candidates, .similar = similar, .utilities = utilities, .aggregation = aggregation,
        .bounds = bounds, .best = best, .action_table = action_table, .chosen = chosen, .block_cols = block_cols,
        .given = given, .n_actions = given || grid ? n_actions : N, .grid = grid && !given,
    };
    return lazy_sets(&args);
}
