"""Approximate L1 k-NN: an inverted file scanned by a compiled L1 kernel.

:class:`KernelIVFMatcher` is the paper's "clustering method to pre-select the situations" with
the exact L1 arithmetic of :mod:`lazyq_torch.matchers.kernels`: the keys are split into
``nlist`` lists by their nearest centroid (L1), a query scans the ``nprobe`` lists whose
centroids are nearest to it (L1), and the distances to the keys scanned are exact, summed in
the kernels' fixed order (bit-equal to :func:`~lazyq_torch.matchers.kernels.reference_l1_distances`,
so to ``CdistMatcher(kernel=True)``).

Why not FAISS ``IndexIVFFlat(METRIC_L1)``: its L1 k-means is slow (~40 s for 1024 lists of
200,000 keys in d = 34 on the development machine) and its list scans are per-vector L1 calls.
Here the centroids are sampled keys (optionally L2 k-means centroids of a sample), the lists
are stored in blocks of 16 keys, list after list, and one compiled call per batch does the
rest for every query: its distances to the centroids, its ``nprobe`` nearest lists, and the
scan of their blocks (8 blocks summed side by side, wherever they lie) with a running top-width.
Sparse keys (most components zero, as the sensor situations) are stored without their zeros
and expanded back in registers: the scan reads memory more than it computes, and reads ~4x
less. Probing per query matters: scanning, for a group of queries sharing a list, the lists
nearest to that list's centroid (so that one kernel call serves the group) drops recall@10 on
the Fig. 4 memory from 0.95 to 0.75 (nlist 1024, nprobe 16, k-means centroids).

The compiled function lives here (it is specific to this index) and is built like the library
of :mod:`lazyq_torch.matchers.native`, with the same compiler, flags and cache directories; it
is used only when that library is available (not with ``LAZYQ_KERNELS=0`` or after
``native.set_enabled(False)``). Otherwise a torch path gives the same results bit for bit
(slowly: it computes every distance).
"""

from __future__ import annotations

import ctypes
import numbers
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from lazyq_torch.matchers import kernels, native
from lazyq_torch.matchers.base import Matcher, MatcherCapabilities, joined
from lazyq_torch.matchers.ties import DEFAULT_MAX_BLOCK_BYTES

SOURCE = r"""
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif

#define LANES 16
#define NO_INDEX INT64_MAX
#define GROUP 8

/* The vector type and operations of the library's other kernels (native.VECTOR_OPS), plus an
   expand of a sparse key's stored components and a <= comparison. */""" + native.VECTOR_OPS + r"""
#if defined(__AVX512F__)
/* A full load then an expand in registers: faster than the memory form (V is padded for the over-read). */
#define VEXPAND(m, p) _mm512_maskz_expand_ps((__mmask16)(m), _mm512_loadu_ps(p))
#define VLESS_EQ(valid, a, x) _mm512_mask_cmp_ps_mask((valid), (a), _mm512_set1_ps(x), _CMP_LE_OQ)
#else
static inline vec VEXPAND(unsigned m, const float* p) {
    vec r; int c = 0; for (int l = 0; l < LANES; l++) r.v[l] = (m >> l) & 1u ? p[c++] : 0.0f; return r;
}
static inline lanemask VLESS_EQ(lanemask valid, vec a, float x) {
    lanemask m = 0; for (int l = 0; l < LANES; l++) if (a.v[l] <= x) m |= 1u << l; return m & valid;
}
#endif

/* Max-heap of w (distance, index) entries ordered lexicographically: the root is the worst. */
static inline int entry_gt(float da, int64_t ia, float db, int64_t ib) {
    return da > db || (da == db && ia > ib);
}

static inline void sift_down(float* hd, int64_t* hi, int64_t size, int64_t pos, float d, int64_t i) {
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

typedef struct { float* hd; int64_t* hi; int64_t w; float bound; int64_t bound_index; } topw;

/* Offer the lanes of `acc` (keys ids[0..15]) whose distance may enter the top-w. */
static inline void offer(topw* t, vec acc, lanemask valid, const int64_t* ids) {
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
            sift_down(t->hd, t->hi, t->w, 0, d, index);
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
    const int64_t* voff, const int64_t* blocks, const lanemask* valid, const int64_t* ids, topw* t)
{
    vec acc[GROUP];
    for (int g = 0; g < G; g++) acc[g] = VZERO();
    if (sparse) {
        const uint16_t* mk[GROUP];
        const float* vp[GROUP];
        for (int g = 0; g < G; g++) { mk[g] = M + blocks[g] * D; vp[g] = V + voff[blocks[g]]; }
        for (int64_t j = 0; j < D; j++) {
            vec qj = VSET1(q[j]);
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
            for (int64_t p = 0; p < nprobe; p++) { pd[p] = INFINITY; probes[p] = NO_INDEX; }
            for (int64_t c = 0; c < nlist; c++)
                if (cd[c] < pd[0]) sift_down(pd, probes, nprobe, 0, cd[c], c);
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
        topw t = {out_d + r * w, out_i + r * w, keep, INFINITY, NO_INDEX};
        for (int64_t j = 0; j < w; j++) { t.hd[j] = INFINITY; t.hi[j] = NO_INDEX; }
        int64_t i = 0;
        for (; i + GROUP <= count; i += GROUP)
            scan_group(GROUP, sparse, q, D, P, M, V, voff, blocks + i, valid + i, ids, &t);
        if (i + 4 <= count) { scan_group(4, sparse, q, D, P, M, V, voff, blocks + i, valid + i, ids, &t); i += 4; }
        if (i + 2 <= count) { scan_group(2, sparse, q, D, P, M, V, voff, blocks + i, valid + i, ids, &t); i += 2; }
        if (i < count) scan_group(1, sparse, q, D, P, M, V, voff, blocks + i, valid + i, ids, &t);
        for (int64_t size = keep - 1; size > 0; size--) {  /* heap -> ascending rows */
            float d = t.hd[size]; int64_t ix = t.hi[size];
            t.hd[size] = t.hd[0]; t.hi[size] = t.hi[0];
            sift_down(t.hd, t.hi, size, 0, d, ix);
        }
        for (int64_t j = 0; j < w; j++) if (t.hi[j] == NO_INDEX) t.hi[j] = -1;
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
"""

_I64 = ctypes.c_int64
_PTR = ctypes.c_void_p

SPARSE_MIN_ZERO_FRACTION = 0.5
"""Keys with at least this fraction of zero components are stored sparse (only the other
components, expanded back during the scan): a scan reads memory more than it computes."""

_SMALL_WORK = 1 << 22
"""Below this many query-key-component triples a search runs on one thread (as in
:mod:`~lazyq_torch.matchers.kernels`)."""


def _build() -> ctypes.CDLL:
    """Compile :data:`SOURCE` with :func:`~lazyq_torch.matchers.native.compile_library` (same flags and cache)."""
    lib = native.compile_library(SOURCE, "lazyq_ivf")
    lib.lq_ivf_search.argtypes = [_PTR, _I64, _I64, _PTR, _I64, _I64, _I64, _PTR, _PTR, _PTR, _PTR, _PTR, _PTR,
                                  _PTR, _I64, _PTR, _PTR]
    lib.lq_ivf_search.restype = _I64
    return lib


_scan = native.BuildOnce(_build, "the KernelIVFMatcher scan does not build, using torch")


def library() -> Optional[ctypes.CDLL]:
    """The compiled list scan, built on first use; None when the library kernels are unavailable
    (disabled, or no compiler) or this one does not build (reported once as a ``RuntimeWarning``)."""
    return _scan.get() if native.available() else None


def available() -> bool:
    """Whether :class:`KernelIVFMatcher` searches run compiled in this process."""
    return library() is not None


def _first_distinct(rows: Tensor) -> Tensor:
    """Positions of the first occurrence of each distinct row (bit for bit), in order of occurrence."""
    if kernels.available():
        return kernels.unique_rows(rows, return_first=True)[2]
    _, inverse = torch.unique(rows, dim=0, return_inverse=True)
    positions = torch.arange(rows.shape[0])
    first = torch.full((int(inverse.max()) + 1,), rows.shape[0], dtype=torch.int64)
    first.scatter_reduce_(0, inverse, positions, reduce="amin")
    return first.sort().values


class KernelIVFMatcher(Matcher):
    """Approximate L1 k-NN by an inverted file scanned by a compiled L1 kernel (CPU).

    Training is lazy, as in :class:`~lazyq_torch.matchers.FaissIVFMatcher`: keys are buffered
    until there are ``nlist * min_points_per_list`` of them or until the first search, whichever
    comes first; with fewer keys then, ``nlist = max(1, ntotal // min_points_per_list)`` lists
    are trained (fewer still if the keys have fewer distinct rows), and ``nprobe`` is capped at
    the lists there are (:attr:`effective_nlist`, :attr:`effective_nprobe`).

    Training draws a sample of ``nlist * train_points_per_list`` keys (from a generator seeded
    with a mix of ``seed``, so that it is no evaluation sample drawn with ``seed`` itself); the
    centroids are its first ``nlist`` distinct rows (``kmeans_iters = 0``, the default), or the
    L2 k-means centroids of the sample (``faiss.Kmeans``, ``kmeans_iters`` iterations). Every
    key then goes to the list whose centroid is nearest *in L1* (ties to the lower list). On the
    Fig. 4 memory, k-means lists give a higher recall per probed list (0.945 against 0.918 at
    nlist 1024, nprobe 16) but are less even (more keys scanned per list) and take ~5 s to train
    instead of ~1 s; sampled keys win at equal time. The index is trained once: keys added later
    go to their nearest list (the packed lists are rebuilt at the next search, O(N));
    :meth:`reset` forgets the training.

    A search assigns each query to its ``nprobe`` nearest lists in L1 (ties to the lower list,
    so the same row always probes the same lists) and returns the exact top-k of the keys in
    them, rows ascending by (distance, index). Each row is a deterministic function of the query
    row alone, whatever the batch or the width, as the tie-breaking of
    :mod:`~lazyq_torch.matchers.ties` requires; ``nprobe >= nlist`` scans every key and gives
    exactly the raw results of ``CdistMatcher(kernel=True)`` (distances bit for bit). Fewer than
    k keys in the probed lists pad with ``+inf`` / ``-1``.

    Keys are stored and searched on CPU whatever their device; results come back on the
    queries' device (CPU for numpy). Memory: the keys as added, plus the packed lists (about a
    third of that for sparse keys).

    Measured on the Fig. 4 memory of 200,000 entries (d = 34, 2 vCPUs shared with another job;
    ``benchmarks/bench_sweeps.py``): nlist 2048, nprobe 48 gives recall@10 0.973 and the whole
    coherence computation takes ~14 s, training included (nprobe 40: 0.965 in ~13 s), against
    68-108 s for FAISS ``IndexIVFFlat`` at recall 0.98 (nlist 1024, nprobe 32).

    Without the compiled kernels (no C compiler, ``LAZYQ_KERNELS=0``) the assignment and the
    scan run in torch with the same summation order (:func:`~lazyq_torch.matchers.kernels.reference_l1_distances`):
    same results bit for bit, at the cost of computing every distance (blocks of at most
    ``max_block_bytes``).

    Args:
        nlist: number of inverted lists.
        nprobe: number of lists scanned per query.
        min_points_per_list: keys per list required to train with the full ``nlist``.
        train_points_per_list: training sample size per list (the sample is at most every key).
        kmeans_iters: L2 k-means iterations on the sample (needs FAISS); 0 takes sampled keys
            as centroids.
        max_block_bytes: memory budget of one block of the torch path and of the tie re-searches.
        n_threads: threads of large searches (and of k-means); None = ``torch.get_num_threads()``
            for the searches and FAISS's global setting for k-means.
        tie_break: ``"random"`` (default) or ``"index"``.
        seed: seed of the tie-breaking generator, of the training sample and of k-means.

    Example:
        >>> matcher = KernelIVFMatcher(nlist=2, nprobe=2, min_points_per_list=1, tie_break="index")
        >>> matcher.add(torch.tensor([[0.0, 0.0], [1.0, 1.0], [3.0, 0.0]]))
        >>> distances, indices = matcher.search(torch.tensor([[0.5, 0.0]]), k=2)
        >>> distances.tolist(), indices.tolist()
        ([[0.5, 1.5]], [[0, 1]])
    """

    def __init__(
        self,
        nlist: int = 2048,
        nprobe: int = 48,
        *,
        min_points_per_list: int = 39,
        train_points_per_list: int = 40,
        kmeans_iters: int = 0,
        max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES,
        n_threads: int | None = None,
        tie_break: str = "random",
        seed: int = 0,
    ) -> None:
        super().__init__(tie_break=tie_break, seed=seed)
        for name, value, low in (("nlist", nlist, 1), ("nprobe", nprobe, 1),
                                 ("min_points_per_list", min_points_per_list, 1),
                                 ("train_points_per_list", train_points_per_list, 1),
                                 ("max_block_bytes", max_block_bytes, 1), ("kmeans_iters", kmeans_iters, 0)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        if n_threads is not None and n_threads < 1:
            raise ValueError(f"n_threads must be None or >= 1, got {n_threads!r}")
        self.nlist = int(nlist)
        self.nprobe = int(nprobe)
        self.min_points_per_list = int(min_points_per_list)
        self.train_points_per_list = int(train_points_per_list)
        self.kmeans_iters = int(kmeans_iters)
        self.max_block_bytes = int(max_block_bytes)
        self.n_threads = n_threads
        self._reset()

    # ----------------------------------------------------------------- state

    def _reset(self) -> None:
        self._chunks: list[Tensor] = []  # keys as added, CPU float32
        self._list_chunks: list[Tensor] = []  # the list of each assigned key, int64
        self._n_assigned = 0  # keys with a list (a prefix of the keys)
        self._centroids: Tensor | None = None
        self._packed_centroids: Tensor | None = None
        self._layout: dict[str, Tensor] | None = None  # see _packed_layout

    @property
    def capabilities(self) -> MatcherCapabilities:
        """Approximate L1 on CPU (its lists are what is searched: never delegated)."""
        return MatcherCapabilities(exact=False, metric="l1", engine="kernel", device="cpu", delegate=False)

    @property
    def effective_nlist(self) -> int | None:
        """The number of lists the index was trained with; None before training."""
        return None if self._centroids is None else int(self._centroids.shape[0])

    @property
    def effective_nprobe(self) -> int | None:
        """The number of lists a search scans; None before training."""
        return None if self._centroids is None else min(self.nprobe, int(self._centroids.shape[0]))

    @property
    def keys(self) -> Tensor | None:
        """The stored keys (N, D) float32 on CPU, in order of addition; None before any add."""
        return joined(self._chunks)

    @property
    def centroids(self) -> Tensor | None:
        """The list centroids (nlist, D) float32; None before training."""
        return self._centroids

    @property
    def lists(self) -> Tensor | None:
        """The list of every key (N,) int64, in order of addition; None before training."""
        if self._centroids is None:
            return None
        if self._n_assigned < self._ntotal:
            self._list_chunks.append(self._nearest_lists(self.keys[self._n_assigned :], 1)[:, 0].contiguous())
            self._n_assigned = self._ntotal
            self._layout = None
        return joined(self._list_chunks)

    def _describe(self) -> str:
        return f"nlist={self.nlist}, nprobe={self.nprobe}, "

    def _add(self, keys: Tensor) -> None:
        self._chunks.append(keys.detach().to("cpu", torch.float32).contiguous())
        self._layout = None
        if self._centroids is None and self._ntotal + keys.shape[0] >= self.nlist * self.min_points_per_list:
            self._train(self._ntotal + keys.shape[0])

    # ----------------------------------------------------------------- training

    def _train(self, n_keys: int) -> None:
        keys = self.keys
        dim = keys.shape[1]
        nlist = min(self.nlist, max(1, n_keys // self.min_points_per_list))
        # Not seed itself: a sample drawn like an evaluation sample (torch.randperm(N) seeded with
        # the same seed) would make its queries the centroids, and their recall perfect.
        generator = torch.Generator().manual_seed((self.seed * 0x9E3779B1 + 0x4B495646) % 2**63)
        n_sample = min(n_keys, nlist * self.train_points_per_list)
        # + 0.0 turns -0.0 into +0.0 (same L1 distances), so rows equal by value are equal by bits.
        sample = keys[torch.randperm(n_keys, generator=generator)[:n_sample]] + 0.0
        distinct = _first_distinct(sample)
        nlist = min(nlist, distinct.numel())
        if self.kmeans_iters == 0 or n_sample <= nlist:
            centroids = sample[distinct[:nlist]]
        else:
            from lazyq_torch.matchers.faiss_backends import faiss_threads, import_faiss

            faiss = import_faiss()
            kmeans = faiss.Kmeans(dim, nlist, niter=self.kmeans_iters, seed=self.seed, min_points_per_centroid=1,
                                  max_points_per_centroid=n_sample, verbose=False)
            with faiss_threads(self.n_threads):
                kmeans.train(np.ascontiguousarray(sample.numpy()))
            centroids = torch.from_numpy(np.array(kmeans.centroids, dtype=np.float32).reshape(nlist, dim))
        self._centroids = centroids.contiguous()
        self._packed_centroids = kernels.pack(self._centroids)
        self._list_chunks = []
        self._n_assigned = 0
        self._layout = None

    def _nearest_lists(self, points: Tensor, n_lists: int) -> Tensor:
        """(B, n_lists) int64: the lists of the nearest centroids (L1), ties to the lower list."""
        nlist = self._centroids.shape[0]
        if n_lists >= nlist:
            return torch.arange(nlist).expand(points.shape[0], nlist).contiguous()
        if kernels.available():
            return kernels.l1_topk(points, self._packed_centroids, nlist, n_lists, n_threads=self.n_threads,
                                   max_bytes=self.max_block_bytes)[1].contiguous()
        rows = max(1, self.max_block_bytes // (12 * nlist))
        out = [kernels.reference_l1_distances(points[start : start + rows], self._centroids)
               .sort(dim=1, stable=True).indices[:, :n_lists]
               for start in range(0, points.shape[0], rows)]
        return torch.cat(out) if out else torch.empty((0, n_lists), dtype=torch.int64)

    def _packed_layout(self) -> dict[str, Tensor]:
        """The keys list after list in blocks of 16: ``list_blocks`` (nlist + 1,), ``sizes``
        (nlist,), ``ids`` (slots,), and ``packed`` (blocks, D, 16), or where most components
        are zero (:data:`SPARSE_MIN_ZERO_FRACTION`) ``masks`` (blocks, D) of the lanes that are
        not zero, their ``values`` and the offset ``value_starts`` (blocks + 1,) of each block's."""
        lists = self.lists
        if self._layout is not None:
            return self._layout
        keys = self.keys
        n_keys, dim = keys.shape
        nlist = self._centroids.shape[0]
        lanes = kernels.LANES
        order = torch.argsort(lists, stable=True)  # by list, then by original index
        sizes = torch.bincount(lists, minlength=nlist)
        list_blocks = torch.zeros(nlist + 1, dtype=torch.int64)
        torch.cumsum((sizes + lanes - 1) // lanes, dim=0, out=list_blocks[1:])
        first_in_order = torch.cumsum(sizes, dim=0) - sizes
        sorted_lists = lists[order]
        slots = list_blocks[sorted_lists] * lanes + torch.arange(n_keys) - first_in_order[sorted_lists]
        n_slots = int(list_blocks[-1]) * lanes
        padded = torch.zeros((n_slots, dim), dtype=torch.float32)
        padded[slots] = keys[order]
        ids = torch.full((n_slots,), -1, dtype=torch.int64)
        ids[slots] = order
        packed = padded.view(-1, lanes, dim).transpose(1, 2).contiguous()
        layout = {"list_blocks": list_blocks, "sizes": sizes.contiguous(), "ids": ids}
        nonzero = packed != 0
        if float(nonzero.sum()) <= (1 - SPARSE_MIN_ZERO_FRACTION) * max(1, n_keys * dim):
            # -0.0 counts as zero: |q - (-0.0)| and |q - 0.0| are the same float.
            bits = (nonzero.to(torch.int32) << torch.arange(lanes, dtype=torch.int32)).sum(dim=2)
            layout["masks"] = torch.from_numpy(bits.numpy().astype(np.uint16).view(np.int16))
            # LANES floats of padding: the scan loads 16 values wherever a block's values start.
            layout["values"] = torch.cat([packed[nonzero], torch.zeros(lanes)])
            value_starts = torch.zeros(packed.shape[0] + 1, dtype=torch.int64)
            torch.cumsum(nonzero.sum(dim=(1, 2)), dim=0, out=value_starts[1:])
            layout["value_starts"] = value_starts
        else:
            layout["packed"] = packed
        self._layout = layout
        return layout

    @property
    def sparse(self) -> bool | None:
        """Whether the packed lists store only the components that are not zero; None before a search."""
        return None if self._layout is None else "masks" in self._layout

    # ----------------------------------------------------------------- search

    def _search_raw(self, queries: Tensor, k: int) -> tuple[Tensor, Tensor]:
        if self._centroids is None:
            self._train(self._ntotal)
        queries = queries.detach().to("cpu", torch.float32).contiguous()
        lib = library()
        if lib is None:
            return self._torch_search(queries, self._nearest_lists(queries, self.effective_nprobe), k)
        layout = self._packed_layout()
        n_queries, dim = queries.shape
        # No tensor op but these two here: small ones stall with 2 torch threads on a busy machine
        # (DESIGN §8). The compiled call picks each query's lists and scans them.
        distances = torch.empty((n_queries, k), dtype=torch.float32)
        indices = torch.empty((n_queries, k), dtype=torch.int64)
        if n_queries == 0:
            return distances, indices
        nlist, nprobe = self._centroids.shape[0], self.effective_nprobe
        sparse = "masks" in layout
        keys = ([1, None, native.pointer(layout["masks"]), native.pointer(layout["values"]),
                 native.pointer(layout["value_starts"])] if sparse else [0, native.pointer(layout["packed"]), None, None, None])
        lists = [native.pointer(layout[name]) for name in ("list_blocks", "sizes", "ids")]
        centroids = native.pointer(self._packed_centroids)

        def task(start: int, stop: int) -> None:
            native.check(lib.lq_ivf_search(native.pointer(queries[start:]), stop - start, dim, centroids, nlist, nprobe,
                                           *keys, *lists, k, native.pointer(distances[start:]),
                                           native.pointer(indices[start:])), "lq_ivf_search")

        work = n_queries * dim * (nlist + self._ntotal * nprobe // nlist)
        threads = native.n_threads() if self.n_threads is None else self.n_threads
        native.run_parallel(task, n_queries, 1 if work < _SMALL_WORK else min(threads, n_queries))
        return distances, indices

    def _torch_search(self, queries: Tensor, probes: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """The same results with torch ops: every distance, the keys outside the probed lists masked."""
        keys, lists = self.keys, self.lists
        n_queries, n_keys = queries.shape[0], keys.shape[0]
        probed = torch.zeros((n_queries, self._centroids.shape[0]), dtype=torch.bool)
        probed.scatter_(1, probes, True)
        keep = min(k, n_keys)
        distances = torch.full((n_queries, k), float("inf"))
        indices = torch.full((n_queries, k), -1, dtype=torch.int64)
        rows = max(1, self.max_block_bytes // (16 * n_keys))
        for start in range(0, n_queries, rows):
            stop = min(start + rows, n_queries)
            block = kernels.reference_l1_distances(queries[start:stop], keys)
            # Ascending by (distance, index) among the scanned keys, the others after them.
            block_d, order = block.sort(dim=1, stable=True)
            scanned = probed[start:stop].gather(1, lists[order])
            first = (~scanned).to(torch.uint8).argsort(dim=1, stable=True)[:, :keep]
            order, block_d, scanned = order.gather(1, first), block_d.gather(1, first), scanned.gather(1, first)
            distances[start:stop, :keep] = torch.where(scanned, block_d, torch.full_like(block_d, float("inf")))
            indices[start:stop, :keep] = torch.where(scanned, order, torch.full_like(order, -1))
        return distances, indices


__all__ = ["KernelIVFMatcher", "available", "library"]
