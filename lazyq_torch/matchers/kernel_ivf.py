"""Approximate L1 k-NN: an inverted file scanned by a compiled L1 kernel (docs/design.md §7.6).

The list scan is ``matchers/csrc/ivf.c``, built by :mod:`lazyq_torch.native` like every library;
where the kernels are off or it does not build, a torch path gives the same results bit for bit.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from lazyq_torch import native
from lazyq_torch.matchers import kernels
from lazyq_torch.matchers.base import joined
from lazyq_torch.matchers.ivf import InvertedFileMatcher
from lazyq_torch.matchers.ties import DEFAULT_MAX_BLOCK_BYTES


SPARSE_MIN_ZERO_FRACTION = 0.5
"""Keys with at least this fraction of zero components are stored sparse (only the other components)."""

_SMALL_WORK = 1 << 22
"""Below this many query-key-component triples a search runs on one thread."""


_SIGNATURES = {"lq_ivf_search": "p i i p i i i p p p p p p p i p p"}
"""The list scan of ``ivf.c`` and its argument codes (:func:`lazyq_torch.native.declare`)."""


_LIBRARY = native.Library(
    "lazyq_ivf",
    [kernels.CSRC / "ivf.c"],
    signatures=_SIGNATURES,
    fallback="the KernelIVFMatcher scan does not build, using torch",
)

# The compiled list scan (None / False where the kernels are off or it does not build) and its SIMD path.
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


class KernelIVFMatcher(InvertedFileMatcher):
    """Approximate L1 k-NN by an inverted file scanned by a compiled L1 kernel (CPU, docs/design.md §7.6).

    A search returns the exact top-k of the keys in each query's ``nprobe`` nearest lists (L1),
    rows ascending by (distance, index), each row a function of its query row alone; fewer keys
    pad with ``+inf`` / ``-1``. ``nprobe >= nlist`` gives exactly the raw results of
    ``CdistMatcher(kernel=True)``. Keys are stored and searched on CPU; results come back on the
    queries' device. The defaults are those of the approximate Fig. 4 coherence at 200,000 entries.

    Args:
        nlist: number of inverted lists.
        nprobe: number of lists scanned per query.
        min_points_per_list: keys per list required to train with the full ``nlist``.
        train_points_per_list: training sample size per list (the sample is at most every key).
        kmeans_iters: L2 k-means iterations on the sample (needs FAISS); 0 takes sampled keys as centroids.
        max_block_bytes: memory budget of one block of the torch path and of the tie re-searches.
        n_threads: threads of large searches and of k-means; None: ``torch.get_num_threads()`` / FAISS's setting.
        tie_break: ``"random"`` (default) or ``"index"``.
        seed: seed of the tie-breaking generator, of the training sample and of k-means.

    Example:
        >>> matcher = KernelIVFMatcher(nlist=2, nprobe=2, min_points_per_list=1, tie_break="index")
        >>> matcher.add(torch.tensor([[0.0, 0.0], [1.0, 1.0], [3.0, 0.0]]))
        >>> distances, indices = matcher.search(torch.tensor([[0.5, 0.0]]), k=2)
        >>> distances.tolist(), indices.tolist()
        ([[0.5, 1.5]], [[0, 1]])
    """

    ENGINE = "kernel"
    CONFIG = (*InvertedFileMatcher.CONFIG, "train_points_per_list", "kmeans_iters")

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
        self._set_sizes(
            nlist=(nlist, 1),
            nprobe=(nprobe, 1),
            min_points_per_list=(min_points_per_list, 1),
            train_points_per_list=(train_points_per_list, 1),
            max_block_bytes=(max_block_bytes, 1),
            kmeans_iters=(kmeans_iters, 0),
        )
        if n_threads is not None and n_threads < 1:
            raise ValueError(f"n_threads must be None or >= 1, got {n_threads!r}")
        self.n_threads = n_threads
        self._reset()

    def _reset(self) -> None:
        self._chunks: list[Tensor] = []  # keys as added, CPU float32
        self._list_chunks: list[Tensor] = []  # the list of each assigned key, int64
        self._n_assigned = 0  # keys with a list (a prefix of the keys)
        self._centroids: Tensor | None = None
        self._packed_centroids: Tensor | None = None
        self._layout: dict[str, Tensor] | None = None  # see _packed_layout

    def stored_keys(self) -> Tensor:
        return self.keys

    def extra_state(self) -> dict[str, Tensor]:
        return {} if self._centroids is None else {"centroids": self._centroids}

    def load_keys(self, keys: Tensor, extra: dict[str, Tensor]) -> None:
        if keys.shape[0]:
            self._chunks = [keys.contiguous()]
        centroids = extra.get("centroids")
        if centroids is not None:
            self._centroids = centroids.contiguous()
            self._packed_centroids = kernels.pack(self._centroids)

    def _trained(self) -> tuple[int, int] | None:
        if self._centroids is None:
            return None
        return int(self._centroids.shape[0]), min(self.nprobe, int(self._centroids.shape[0]))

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

    def _add(self, keys: Tensor) -> None:
        self._chunks.append(keys.detach().to("cpu", torch.float32).contiguous())
        self._layout = None
        if self._centroids is None and self._ntotal + keys.shape[0] >= self.nlist * self.min_points_per_list:
            self._train(self._ntotal + keys.shape[0])

    def _train(self, n_keys: int) -> None:
        keys = self.keys
        dim = keys.shape[1]
        nlist = min(self.nlist, max(1, n_keys // self.min_points_per_list))
        # Not seed itself: a sample drawn like an evaluation sample would make its queries the centroids.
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

    def _search_raw(self, queries: Tensor, k: int) -> tuple[Tensor, Tensor]:
        if self._centroids is None:
            self._train(self._ntotal)
        queries = queries.detach().to("cpu", torch.float32).contiguous()
        lib = library()
        if lib is None:
            return self._torch_search(queries, self._nearest_lists(queries, self.effective_nprobe), k)
        layout = self._packed_layout()
        n_queries, dim = queries.shape
        # No tensor op but these two: small ones stall with 2 torch threads on a busy machine (docs/design.md §8).
        distances = torch.empty((n_queries, k), dtype=torch.float32)
        indices = torch.empty((n_queries, k), dtype=torch.int64)
        if n_queries == 0:
            return distances, indices
        nlist, nprobe = self._centroids.shape[0], self.effective_nprobe
        if "masks" in layout:
            keys = [1, None, *(native.pointer(layout[name]) for name in ("masks", "values", "value_starts"))]
        else:
            keys = [0, native.pointer(layout["packed"]), None, None, None]
        lists = [native.pointer(layout[name]) for name in ("list_blocks", "sizes", "ids")]
        shared = [dim, native.pointer(self._packed_centroids), nlist, nprobe, *keys, *lists, k]

        def task(start: int, stop: int) -> None:
            status = lib.lq_ivf_search(
                native.pointer(queries[start:]),
                stop - start,
                *shared,
                native.pointer(distances[start:]),
                native.pointer(indices[start:]),
            )
            native.check(status, "lq_ivf_search")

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
