"""Approximate L1 k-NN: an inverted file scanned by a compiled L1 kernel.

:class:`KernelIVFMatcher` is the paper's "clustering method to pre-select the situations" with
the exact L1 arithmetic of :mod:`lazyq_torch.matchers.kernels`: the keys are split into
``nlist`` lists by their nearest centroid (L1), a query scans the ``nprobe`` lists whose
centroids are nearest to it (L1), and the distances to the keys scanned are exact, summed in
the kernels' fixed order (bit-equal to :func:`~lazyq_torch.matchers.kernels.reference_l1_distances`,
so to ``CdistMatcher(kernel=True)``).

Why not FAISS ``IndexIVFFlat(METRIC_L1)``: its L1 k-means is slow on large memories and its
list scans are per-vector L1 calls (``benchmarks/bench_sweeps.py``, ``benchmarks/README.md``).
Here the centroids are sampled keys (optionally L2 k-means centroids of a sample), the lists
are stored in blocks of 16 keys, list after list, and one compiled call per batch does the
rest for every query: its distances to the centroids, its ``nprobe`` nearest lists, and the
scan of their blocks (8 blocks summed side by side, wherever they lie) with a running top-width.
Sparse keys (most components zero, as the sensor situations) are stored without their zeros
and expanded back in registers: the scan reads memory more than it computes, and reads ~4x
less. Probing per query matters: scanning, for a group of queries sharing a list, the lists
nearest to that list's centroid (so that one kernel call serves the group) drops recall@10 on
the Fig. 4 memory from 0.95 to 0.75 (nlist 1024, nprobe 16, k-means centroids).

The compiled function is specific to this index (``matchers/csrc/ivf.c``, on the vector ops and
heaps of ``lazyq_torch/csrc/lazyq_simd.h``) and is built by :mod:`lazyq_torch.native` like every
library, with the same compiler, flags and cache directories; it is not used with
``LAZYQ_KERNELS=0`` or after ``native.set_enabled(False)``. Otherwise a torch path gives the same
results bit for bit (slowly: it computes every distance).
"""

from __future__ import annotations

import numbers

import numpy as np
import torch
from torch import Tensor

from lazyq_torch import native
from lazyq_torch.matchers import kernels
from lazyq_torch.matchers.base import INVERTED_LISTS_REASON, Matcher, MatcherCapabilities, joined
from lazyq_torch.matchers.state import check_centroids
from lazyq_torch.matchers.ties import DEFAULT_MAX_BLOCK_BYTES


SPARSE_MIN_ZERO_FRACTION = 0.5
"""Keys with at least this fraction of zero components are stored sparse (only the other
components, expanded back during the scan): a scan reads memory more than it computes."""

_SMALL_WORK = 1 << 22
"""Below this many query-key-component triples a search runs on one thread (as in
:mod:`~lazyq_torch.matchers.kernels`)."""


_SIGNATURES = {
    "lq_ivf_search": "p i i p i i i p p p p p p p i p p",
}
"""The list scan of ``ivf.c`` and its argument codes (:func:`lazyq_torch.native.declare`)."""


_LIBRARY = native.Library(
    "lazyq_ivf",
    [kernels.CSRC / "ivf.c"],
    signatures=_SIGNATURES,
    fallback="the KernelIVFMatcher scan does not build, using torch",
)

# The compiled list scan (``matchers/csrc/ivf.c``, built on first use; None / False where the kernels
# are disabled or it does not build: the torch path then gives the same results) and its SIMD path.
library = _LIBRARY.get
available = _LIBRARY.available
simd_path = _LIBRARY.simd_path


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
    Fig. 4 memory, k-means lists give a higher recall per probed list but are less even (more
    keys scanned per list) and take several times longer to train; sampled keys win at equal
    time. The index is trained once: keys added later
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

    The defaults (nlist 2048, nprobe 48) are those of the approximate Fig. 4 coherence at
    200,000 entries (``benchmarks/bench_sweeps.py``: recall and time in ``benchmarks/README.md``).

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
        for name, value, low in (
            ("nlist", nlist, 1),
            ("nprobe", nprobe, 1),
            ("min_points_per_list", min_points_per_list, 1),
            ("train_points_per_list", train_points_per_list, 1),
            ("max_block_bytes", max_block_bytes, 1),
            ("kmeans_iters", kmeans_iters, 0),
        ):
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

    IMMUTABLE_REASON = INVERTED_LISTS_REASON

    def state_config(self) -> dict:
        return {
            **super().state_config(),
            "nlist": self.nlist,
            "nprobe": self.nprobe,
            "min_points_per_list": self.min_points_per_list,
            "train_points_per_list": self.train_points_per_list,
            "kmeans_iters": self.kmeans_iters,
        }

    def stored_keys(self) -> Tensor:
        return self.keys

    def extra_state(self) -> dict[str, Tensor]:
        """The centroids once trained (each key's list is its nearest centroid: recomputed on load)."""
        return {} if self._centroids is None else {"centroids": self._centroids}

    def check_extra_state(self, extra: dict[str, Tensor], keys: Tensor) -> None:
        check_centroids(self, extra, keys)

    def load_keys(self, keys: Tensor, extra: dict[str, Tensor]) -> None:
        if keys.shape[0]:
            self._chunks = [keys.contiguous()]
        centroids = extra.get("centroids")
        if centroids is not None:
            self._centroids = centroids.contiguous()
            self._packed_centroids = kernels.pack(self._centroids)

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
            kmeans = faiss.Kmeans(
                dim,
                nlist,
                niter=self.kmeans_iters,
                seed=self.seed,
                min_points_per_centroid=1,
                max_points_per_centroid=n_sample,
                verbose=False,
            )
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
            return kernels.l1_topk(
                points, self._packed_centroids, nlist, n_lists, n_threads=self.n_threads, max_bytes=self.max_block_bytes
            )[1].contiguous()
        rows = max(1, self.max_block_bytes // (12 * nlist))
        out = [
            kernels.reference_l1_distances(points[start : start + rows], self._centroids)
            .sort(dim=1, stable=True)
            .indices[:, :n_lists]
            for start in range(0, points.shape[0], rows)
        ]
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
        # (docs/design.md §8). The compiled call picks each query's lists and scans them.
        distances = torch.empty((n_queries, k), dtype=torch.float32)
        indices = torch.empty((n_queries, k), dtype=torch.int64)
        if n_queries == 0:
            return distances, indices
        nlist, nprobe = self._centroids.shape[0], self.effective_nprobe
        sparse = "masks" in layout
        keys = (
            [
                1,
                None,
                native.pointer(layout["masks"]),
                native.pointer(layout["values"]),
                native.pointer(layout["value_starts"]),
            ]
            if sparse
            else [0, native.pointer(layout["packed"]), None, None, None]
        )
        lists = [native.pointer(layout[name]) for name in ("list_blocks", "sizes", "ids")]
        centroids = native.pointer(self._packed_centroids)

        def task(start: int, stop: int) -> None:
            native.check(
                lib.lq_ivf_search(
                    native.pointer(queries[start:]),
                    stop - start,
                    dim,
                    centroids,
                    nlist,
                    nprobe,
                    *keys,
                    *lists,
                    k,
                    native.pointer(distances[start:]),
                    native.pointer(indices[start:]),
                ),
                "lq_ivf_search",
            )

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


__all__ = ["KernelIVFMatcher", "available", "library", "simd_path"]
