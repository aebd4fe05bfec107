"""FAISS backends: exact ``IndexFlat`` (``METRIC_L1``, or ``METRIC_L2`` square-rooted) and
approximate ``IndexIVFFlat`` with ``METRIC_L1`` (docs/design.md §7.1, §7.6).

FAISS runs on CPU on float32 numpy copies; results come back to the queries' device, FAISS's
``FLT_MAX`` padding as ``+inf``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lazyq_torch.matchers.base import Matcher, MatcherCapabilities
from lazyq_torch.matchers.cdist import check_metric
from lazyq_torch.matchers.ivf import InvertedFileMatcher


def import_faiss() -> Any:
    """Import FAISS on first use, so that ``lazyq_torch.matchers`` imports without it."""
    try:
        import faiss
    except ImportError as error:  # pragma: no cover - faiss-cpu is a dependency
        raise ImportError("the FAISS matchers need the faiss package: pip install faiss-cpu") from error
    return faiss


@contextlib.contextmanager
def faiss_threads(n_threads: int | None) -> Iterator[None]:
    """Run the block with ``n_threads`` OpenMP threads in FAISS (None: the global setting, docs/design.md §8)."""
    if n_threads is None:
        yield
        return
    faiss = import_faiss()
    previous = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(n_threads)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(previous)


def _to_numpy(tensor: Tensor) -> np.ndarray:
    return np.ascontiguousarray(tensor.detach().to("cpu", torch.float32).numpy())


class _FaissMatcher(Matcher):
    """Shared plumbing of the FAISS backends: CPU copies, thread count, padding."""

    def __init__(self, *, n_threads: int | None = None, tie_break: str = "random", seed: int = 0) -> None:
        super().__init__(tie_break=tie_break, seed=seed)
        if n_threads is not None and n_threads < 1:
            raise ValueError(f"n_threads must be None or >= 1, got {n_threads!r}")
        self.n_threads = n_threads
        self._faiss = import_faiss()
        self._index: Any = None

    def _search_raw(self, queries: Tensor, k: int) -> tuple[Tensor, Tensor]:
        with faiss_threads(self.n_threads):
            distances, indices = self._index.search(_to_numpy(queries), k)
        distances, indices = torch.from_numpy(distances), torch.from_numpy(indices)
        distances[indices < 0] = float("inf")
        return distances, indices

    def _reset(self) -> None:
        self._index = None


class FaissFlatMatcher(_FaissMatcher):
    """Exact k-NN by ``faiss.IndexFlat(D, faiss.METRIC_L1)``, the fastest exact backend on CPU.

    With ``metric="l2"`` every distance is FAISS's per-pair squared L2 sum (never the BLAS form,
    whose rounding depends on the other keys), square-rooted: bit-equal for bit-equal keys.
    ``replace`` writes the index's own storage (O(n D)); ``remove`` is FAISS's ``remove_ids`` (O(N D)).

    Args:
        metric: ``"l1"`` (default) or ``"l2"``.
        n_threads: OpenMP threads during ``add``/``search``; None leaves FAISS's global setting
            (use 1 for tiny per-step searches, docs/design.md §8).
        tie_break: ``"random"`` (default) or ``"index"``.
        seed: seed of the tie-breaking generator.
    """

    def __init__(
        self, *, metric: str = "l1", n_threads: int | None = None, tie_break: str = "random", seed: int = 0
    ) -> None:
        super().__init__(n_threads=n_threads, tie_break=tie_break, seed=seed)
        self.metric = check_metric(metric)
        self._keys: np.ndarray | None = None  # a numpy view of the index's key storage

    @property
    def capabilities(self) -> MatcherCapabilities:
        return MatcherCapabilities(
            exact=True, metric=self.metric, engine="faiss", device="cpu", delegate=False, mutable=True
        )

    def state_config(self) -> dict:
        return {**super().state_config(), "metric": self.metric}

    def _describe(self) -> str:
        return f"metric={self.metric!r}, " if self.metric != "l1" else ""

    def stored_keys(self) -> Tensor:
        return torch.from_numpy(self._stored_keys().copy())

    def remove_keys(self, ids: Tensor) -> None:
        with faiss_threads(self.n_threads):
            removed = self._index.remove_ids(np.ascontiguousarray(ids.numpy()))
        self._keys = None  # the storage was compacted (and may have moved)
        if removed != ids.numel():  # pragma: no cover - FAISS removes every id in [0, ntotal)
            raise RuntimeError(f"FAISS removed {removed} of {ids.numel()} keys")

    def replace_keys(self, ids: Tensor, keys: Tensor) -> None:
        # IndexFlat keeps nothing derived from its keys: writing its storage is the whole update.
        self._stored_keys()[ids.numpy()] = _to_numpy(keys)

    WIDE_SEARCH = 64
    """From this width on a search selects from FAISS's pairwise L1 distances (the same sums as its
    search) with ``torch.topk``: FAISS's heap costs ``log(width)`` per key."""

    def _add(self, keys: Tensor) -> None:
        if self._index is None:
            metric = self._faiss.METRIC_L1 if self.metric == "l1" else self._faiss.METRIC_L2
            self._index = self._faiss.IndexFlat(int(keys.shape[1]), metric)
        with faiss_threads(self.n_threads):
            self._index.add(_to_numpy(keys))
        self._keys = None  # the index's storage may have moved

    def _reset(self) -> None:
        super()._reset()
        self._keys = None

    def _stored_keys(self) -> np.ndarray:
        """(N, D) a numpy view of the index's key storage."""
        if self._keys is None:
            index = self._index
            self._keys = self._faiss.rev_swig_ptr(index.get_xb(), index.ntotal * index.d).reshape(index.ntotal, index.d)
        return self._keys

    def _distances(self, queries: Tensor) -> Tensor:
        """(B, N): FAISS's pairwise L1 distances (the sums of its search), or its per-pair squared L2 sums square-rooted."""
        faiss, array, stored = self._faiss, _to_numpy(queries), self._stored_keys()
        if self.metric == "l1":
            with faiss_threads(self.n_threads):
                return torch.from_numpy(faiss.pairwise_distances(array, stored, metric=faiss.METRIC_L1))
        distances = np.empty((array.shape[0], stored.shape[0]), dtype=np.float32)
        with faiss_threads(self.n_threads):
            faiss.pairwise_extra_distances(
                stored.shape[1],
                array.shape[0],
                faiss.swig_ptr(array),
                stored.shape[0],
                faiss.swig_ptr(stored),
                faiss.METRIC_L2,
                0,
                faiss.swig_ptr(distances),
            )
        return torch.from_numpy(np.sqrt(distances, out=distances))

    def _search_raw(self, queries: Tensor, k: int) -> tuple[Tensor, Tensor]:
        """FAISS's search; from :attr:`WIDE_SEARCH` on (and for L2), its pairwise distances and ``torch.topk``."""
        if k < self.WIDE_SEARCH and self.metric == "l1":  # L2: always the per-pair sums (see the class)
            return super()._search_raw(queries, k)
        block = max(1, (64 * 2**20) // (4 * self._index.ntotal))  # (rows, N) distances: <= 64 MiB
        parts = [
            torch.topk(self._distances(queries[start : start + block]), k, dim=1, largest=False, sorted=True)
            for start in range(0, queries.shape[0], block)
        ]
        return torch.cat([part.values for part in parts]), torch.cat([part.indices for part in parts])


class FaissIVFMatcher(InvertedFileMatcher, _FaissMatcher):
    """Approximate k-NN by ``faiss.IndexIVFFlat(quantizer, D, nlist, faiss.METRIC_L1)``: k-means
    lists, trained lazily (docs/design.md §7.6); distances are the exact L1 distances of the keys
    scanned, and ``nprobe >= nlist`` is exact.

    Args:
        nlist: number of inverted lists (k-means centroids).
        nprobe: number of lists scanned per query.
        min_points_per_list: keys per list required to train with the full ``nlist``.
        n_threads: OpenMP threads during ``add``/``search``/training; None leaves the global setting.
        tie_break: ``"random"`` (default) or ``"index"``.
        seed: seed of the tie-breaking generator and of k-means.
    """

    ENGINE = "faiss"

    def __init__(
        self,
        nlist: int = 100,
        nprobe: int = 10,
        *,
        min_points_per_list: int = 39,
        n_threads: int | None = None,
        tie_break: str = "random",
        seed: int = 0,
    ) -> None:
        super().__init__(n_threads=n_threads, tie_break=tie_break, seed=seed)
        self._set_sizes(nlist=(nlist, 1), nprobe=(nprobe, 1), min_points_per_list=(min_points_per_list, 1))
        self._pending: list[np.ndarray] = []
        self._quantizer: Any = None

    def _trained(self) -> tuple[int, int] | None:
        return None if self._index is None else (int(self._index.nlist), int(self._index.nprobe))

    def stored_keys(self) -> Tensor:
        """The pending keys before training, else the keys read from the inverted lists, in id order."""
        if self._index is None:
            return torch.from_numpy(np.concatenate(self._pending))
        faiss, index = self._faiss, self._index
        keys = np.empty((index.ntotal, index.d), dtype=np.float32)
        lists = index.invlists
        for number in range(index.nlist):
            size = lists.list_size(number)
            if size:
                ids = faiss.rev_swig_ptr(lists.get_ids(number), size)
                codes = faiss.rev_swig_ptr(lists.get_codes(number), size * index.code_size)
                keys[ids] = codes.view(np.float32).reshape(size, index.d)
        return torch.from_numpy(keys)

    def extra_state(self) -> dict[str, Tensor]:
        """The centroids (effective nlist, D) once trained."""
        if self._index is None:
            return {}
        return {"centroids": torch.from_numpy(self._quantizer.reconstruct_n(0, self._quantizer.ntotal))}

    def load_keys(self, keys: Tensor, extra: dict[str, Tensor]) -> None:
        array = np.ascontiguousarray(keys.numpy())
        if "centroids" not in extra:
            self._pending = [array] if len(array) else []
            return
        faiss = self._faiss
        centroids = np.ascontiguousarray(extra["centroids"].numpy())
        self._quantizer = faiss.IndexFlat(centroids.shape[1], faiss.METRIC_L1)
        self._quantizer.add(centroids)
        index = faiss.IndexIVFFlat(self._quantizer, centroids.shape[1], centroids.shape[0], faiss.METRIC_L1)
        with faiss_threads(self.n_threads):
            index.add(array)  # each key to its nearest centroid, as when it was first added
        index.nprobe = min(self.nprobe, centroids.shape[0])
        self._index = index

    def _add(self, keys: Tensor) -> None:
        array = _to_numpy(keys)
        if self._index is not None:
            with faiss_threads(self.n_threads):
                self._index.add(array)
            return
        self._pending.append(array)
        if sum(len(chunk) for chunk in self._pending) >= self.nlist * self.min_points_per_list:
            self._train()

    def _reset(self) -> None:
        super()._reset()
        self._pending = []
        self._quantizer = None

    def _search_raw(self, queries: Tensor, k: int) -> tuple[Tensor, Tensor]:
        if self._index is None:
            self._train()
        return super()._search_raw(queries, k)

    def _train(self) -> None:
        faiss = self._faiss
        keys = np.concatenate(self._pending)
        n_keys, dim = keys.shape
        nlist = min(self.nlist, max(1, n_keys // self.min_points_per_list))
        # IndexIVFFlat does not own its quantizer: keep a reference, or Python frees it.
        self._quantizer = faiss.IndexFlat(dim, faiss.METRIC_L1)
        index = faiss.IndexIVFFlat(self._quantizer, dim, nlist, faiss.METRIC_L1)
        index.cp.seed = self.seed
        # nlist was sized above; this only silences FAISS's "please provide more points" warning.
        index.cp.min_points_per_centroid = 1
        with faiss_threads(self.n_threads):
            index.train(keys)
            index.add(keys)
        index.nprobe = min(self.nprobe, nlist)
        self._index = index
        self._pending = []
