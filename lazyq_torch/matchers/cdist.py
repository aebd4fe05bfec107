"""Exact L1 k-NN in torch: ``torch.cdist(p=1)`` + ``topk`` on blocks, on any device; optionally
the compiled CPU kernel of :mod:`lazyq_torch.matchers.kernels` (``kernel=True``)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from lazyq_torch.matchers import kernels
from lazyq_torch.matchers.base import Matcher, MatcherCapabilities, joined
from lazyq_torch.matchers.inputs import check_device_argument
from lazyq_torch.matchers.ties import DEFAULT_MAX_BLOCK_BYTES
from lazyq_torch.native import torch_threads  # re-exported

METRICS = {"l1": 1.0, "l2": 2.0}
"""The named metrics of the exact matchers and their Minkowski exponents."""


def check_metric(metric: object, allowed: tuple[str, ...] = tuple(METRICS)) -> str:
    """``metric`` if it is one of ``allowed``, else a ``ValueError`` naming them."""
    if not isinstance(metric, str) or metric not in allowed:
        raise ValueError(f"metric must be one of {list(allowed)}, got {metric!r}")
    return metric


_SUMS_AS_KERNELS: dict[int, bool] = {}


def cdist_sums_as_kernels(dim: int) -> bool:
    """Whether this torch's CPU ``torch.cdist(p=1)`` of ``dim`` components gives the compiled kernels'
    distances bit for bit (docs/design.md §8), checked once per D; False where the kernels do not build."""
    known = _SUMS_AS_KERNELS.get(dim)
    if known is None:
        if not kernels.available():
            return False
        generator = torch.Generator().manual_seed(20261217)
        scale = 10.0 ** (6 * torch.rand(2, 48, dim, generator=generator) - 3)
        queries, keys = (torch.randn(2, 48, dim, generator=generator) * scale).unbind(0)
        ours = kernels.l1_distances(queries, kernels.pack(keys), keys.shape[0], n_threads=1)
        theirs = torch.cdist(queries, keys, p=1.0, compute_mode="donot_use_mm_for_euclid_dist")
        known = _SUMS_AS_KERNELS[dim] = bool(torch.equal(ours, theirs))
    return known


def block_shape(n_queries: int, n_keys: int, max_block_bytes: int) -> tuple[int, int]:
    """(query rows, key columns) of a float32 distance block within ``max_block_bytes``: whole key
    rows unless one query row against all N keys exceeds the budget."""
    budget = max(1, max_block_bytes // 4)
    if n_keys <= budget:
        return max(1, min(n_queries, budget // n_keys)), n_keys
    return 1, budget


class CdistMatcher(Matcher):
    """Exact k-NN by ``torch.cdist`` + ``topk`` by blocks on the keys' device (docs/design.md §7.1),
    or with ``kernel=True`` by the compiled L1 kernel on CPU (:class:`KernelMatcher`).

    Args:
        p: Minkowski exponent: 1 (L1, the matcher contract) or another, true ``p``-norm distances.
        metric: ``"l1"`` (p = 1) or ``"l2"`` (p = 2, exact per-pair sums, never the matmul form);
            None (default) takes ``p``; a ``metric`` with a different ``p`` is refused.
        device: where keys are stored and distances computed; None: the device of the first added
            keys (CPU for numpy). A device this torch cannot use is refused here.
        max_block_bytes: memory budget of one distance block (default 256 MiB).
        n_threads: torch intra-op threads during ``add``/``search`` on CPU; None leaves the global setting.
        tie_break: ``"random"`` (default) or ``"index"``.
        seed: seed of the tie-breaking generator.
        kernel: use the compiled L1 kernel on CPU when ``p = 1`` (default False: torch.cdist).

    Example:
        >>> matcher = CdistMatcher()
        >>> matcher.add(torch.tensor([[0.0, 0.0], [1.0, 1.0], [3.0, 0.0]]))
        >>> distances, indices = matcher.search(torch.tensor([[0.5, 0.0]]), k=2)
        >>> distances.tolist(), indices.tolist()
        ([[0.5, 1.5]], [[0, 1]])
    """

    def __init__(
        self,
        p: float = 1.0,
        *,
        metric: str | None = None,
        device: str | torch.device | None = None,
        max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES,
        n_threads: int | None = None,
        tie_break: str = "random",
        seed: int = 0,
        kernel: bool = False,
    ) -> None:
        super().__init__(tie_break=tie_break, seed=seed)
        if not p >= 0:
            raise ValueError(f"p must be >= 0, got {p!r}")
        if metric is not None:
            if p not in (1.0, METRICS[check_metric(metric)]):
                raise ValueError(f"metric={metric!r} means p={METRICS[metric]:g}, got p={p!r} too: give one of them")
            p = METRICS[metric]
        device = check_device_argument(device)
        if max_block_bytes < 1:
            raise ValueError(f"max_block_bytes must be >= 1, got {max_block_bytes!r}")
        if n_threads is not None and n_threads < 1:
            raise ValueError(f"n_threads must be None or >= 1, got {n_threads!r}")
        self.p = float(p)
        self.device = torch.device(device) if device is not None else None
        self.max_block_bytes = int(max_block_bytes)
        self.n_threads = n_threads
        self.kernel = bool(kernel)
        self._chunks: list[Tensor] = []
        self._packed: Tensor | None = None
        self._columns: Tensor | None = None  # kernels.sparse_columns of _packed
        self._owned: Tensor | None = None  # the joined keys once copied by replace (never the caller's)

    @property
    def keys(self) -> Tensor | None:
        """The stored keys (N, D) float32 on the matcher's device, None before any add."""
        return joined(self._chunks)

    @property
    def uses_kernel(self) -> bool:
        """Whether searches run in the compiled kernel (``kernel=True``, CPU keys, p = 1, built)."""
        return self.kernel and self._on_cpu_l1()

    @property
    def capabilities(self) -> MatcherCapabilities:
        """Exact; delegable for p = 1 (the lazy policy's compiled engine may compute its searches)."""
        return MatcherCapabilities(
            exact=True,
            metric=self.metric,
            engine="kernel" if self.uses_kernel else "torch",
            device=None if self.device is None else self.device.type,
            delegate=self.p == 1.0,
            mutable=True,
        )

    @property
    def metric(self) -> str:
        """``"l1"``, ``"l2"`` or ``"l<p>"``: the distance of the searches."""
        return "l1" if self.p == 1.0 else f"l{self.p:g}"

    def state_config(self) -> dict:
        return {**super().state_config(), "p": self.p}

    def _add(self, keys: Tensor) -> None:
        if self.device is None:
            self.device = keys.device
        self._chunks.append(keys.to(self.device).contiguous())
        self._packed = None

    def _reset(self) -> None:
        self._chunks = []
        self._packed = self._owned = None

    def stored_keys(self) -> Tensor:
        return self.keys

    def remove_keys(self, ids: Tensor) -> None:
        keys = self.keys
        keep = torch.ones(keys.shape[0], dtype=torch.bool)
        keep[ids] = False
        self._chunks = [keys[keep.to(keys.device)].contiguous()]
        self._owned = self._chunks[0]
        self._packed = self._columns = None  # packed again at the next search that needs them

    def replace_keys(self, ids: Tensor, keys: Tensor) -> None:
        stored = self.keys
        if stored is not self._owned:  # the first add may have kept the caller's own tensor: never write into it
            stored = self._owned = stored.clone()
            self._chunks = [stored]
        stored[ids.to(stored.device)] = keys.to(stored.device)
        packed = self._packed
        if packed is None:
            return
        blocks, lanes = np.divmod(ids.numpy(), kernels.LANES)
        packed[torch.from_numpy(blocks), :, torch.from_numpy(lanes)] = keys.to("cpu")
        if self._columns is not None:  # the block columns of the blocks written, recomputed
            for block in np.unique(blocks).tolist():
                kernels._call("lq_sparse_columns", packed, packed.shape[1], block, block + 1, self._columns)
        # A new tensor object over the same storage: the memo of kernels._dense_topk is keyed by identity.
        self._packed = packed.view(packed.shape)

    def _describe(self) -> str:
        return f"p={self.p}, device={str(self.device) if self.device is not None else None!r}, "

    def _packed_keys(self) -> tuple[Tensor, Tensor | None]:
        """The kernel's packed keys and their block columns, made once per set of keys."""
        if self._packed is None:
            self._packed = kernels.pack(self.keys)
            self._columns = kernels.sparse_columns(self._packed)  # once per memory, not per search
        return self._packed, self._columns

    def _on_cpu_l1(self) -> bool:
        """p = 1 with the keys on CPU and the compiled kernels built."""
        return self.p == 1.0 and (self.device is None or self.device.type == "cpu") and kernels.available()

    def _dense(self) -> bool:
        # torch's searches of p = 1 on CPU, when one query row against every key fits max_block_bytes
        return not self.kernel and self._on_cpu_l1() and 4 * max(1, self._ntotal) <= self.max_block_bytes

    def _dense_rows(self) -> int:
        return max(1, min(self.DENSE_BLOCK, self.max_block_bytes // 4) // self._ntotal)

    def _distances(self, queries: Tensor) -> Tensor:
        with torch_threads(self.n_threads):
            return torch.cdist(queries, self.keys, p=1.0, compute_mode="donot_use_mm_for_euclid_dist")

    def _kernel_keys(self) -> tuple[Tensor, Tensor | None] | None:
        return self._packed_keys() if self.uses_kernel and self._ntotal else None

    def _search_raw(self, queries: Tensor, k: int) -> tuple[Tensor, Tensor]:
        keys = self.keys
        if self.uses_kernel:
            packed, columns = self._packed_keys()
            return kernels.l1_topk(
                queries,
                packed,
                keys.shape[0],
                k,
                n_threads=self.n_threads,
                max_bytes=self.max_block_bytes,
                columns=columns,
            )
        queries = queries.to(keys.device)
        n_queries, n_keys = queries.shape[0], keys.shape[0]
        rows, columns = block_shape(n_queries, n_keys, self.max_block_bytes)
        distances = torch.empty((n_queries, k), dtype=torch.float32, device=keys.device)
        indices = torch.empty((n_queries, k), dtype=torch.int64, device=keys.device)
        threads = self.n_threads if keys.device.type == "cpu" else None
        with torch_threads(threads):
            for start in range(0, n_queries, rows):
                block_distances, block_indices = self._block_top_k(queries[start : start + rows], keys, k, columns)
                distances[start : start + rows] = block_distances
                indices[start : start + rows] = block_indices
        return distances, indices

    def _block_top_k(self, queries: Tensor, keys: Tensor, k: int, columns: int) -> tuple[Tensor, Tensor]:
        """Sorted top-k of ``queries`` (b, D) over ``keys`` (N, D), k <= N, by blocks of ``columns`` keys."""
        best_distances = best_indices = None
        for start in range(0, keys.shape[0], columns):  # never the matmul form: duplicates must be bit-equal
            block = torch.cdist(
                queries, keys[start : start + columns], p=self.p, compute_mode="donot_use_mm_for_euclid_dist"
            )
            block_distances, block_indices = block.topk(min(k, block.shape[1]), dim=1, largest=False, sorted=False)
            block_indices += start
            if best_distances is not None:
                block_distances = torch.cat([best_distances, block_distances], dim=1)
                block_indices = torch.cat([best_indices, block_indices], dim=1)
                if block_distances.shape[1] > k:
                    block_distances, selected = block_distances.topk(k, dim=1, largest=False, sorted=False)
                    block_indices = block_indices.gather(1, selected)
            best_distances, best_indices = block_distances, block_indices
        best_distances, order = best_distances.sort(dim=1)
        return best_distances, best_indices.gather(1, order)


class KernelMatcher(CdistMatcher):
    """Exact L1 k-NN by the compiled CPU kernel (:func:`lazyq_torch.matchers.kernels.l1_topk`;
    docs/design.md §8); ``torch.cdist`` where the kernel does not build (one ``RuntimeWarning``).

    Args:
        metric: ``"l1"`` only (the kernel's arithmetic); L2 is :class:`CdistMatcher` or ``auto``.
        n_threads: threads of large calls (None: ``torch.get_num_threads()``).
        max_block_bytes: budget of a dense block of very wide searches.
        tie_break: ``"random"`` (default) or ``"index"``.
        seed: seed of the tie-breaking generator.

    Example:
        >>> matcher = KernelMatcher(tie_break="index")
        >>> matcher.add(torch.tensor([[0.0, 0.0], [1.0, 1.0], [3.0, 0.0]]))
        >>> matcher.search(torch.tensor([[0.5, 0.0]]), k=2)[1].tolist()
        [[0, 1]]
    """

    def __init__(
        self,
        *,
        metric: str = "l1",
        n_threads: int | None = None,
        max_block_bytes: int = DEFAULT_MAX_BLOCK_BYTES,
        tie_break: str = "random",
        seed: int = 0,
    ) -> None:
        if metric != "l1":
            raise ValueError(
                f"metric must be 'l1' for the compiled L1 kernel, got {metric!r}: "
                "use CdistMatcher(metric='l2') or AutoMatcher(metric='l2') for L2"
            )
        super().__init__(
            1.0,
            device="cpu",
            max_block_bytes=max_block_bytes,
            n_threads=n_threads,
            tie_break=tie_break,
            seed=seed,
            kernel=True,
        )

    def state_config(self) -> dict:
        config = super().state_config()
        del config["p"]
        return {**config, "metric": "l1"}

    def _describe(self) -> str:
        return f"uses_kernel={self.uses_kernel}, "
