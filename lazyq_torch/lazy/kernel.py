"""The lazy-Q decision in one compiled call, ``lq_lazy_sets`` of ``lazy/csrc/decision.c``
(docs/design.md §7.2, §8): :class:`LazyKernel` and :func:`lazy_sets`, equal bit for bit to two
searches of the kernel matchers. Every method needs :func:`available` (callers test it).
"""

from __future__ import annotations

import copy
from pathlib import Path

import torch
from torch import Tensor

from lazyq_torch import native
from lazyq_torch.checks import all_finite
from lazyq_torch.lazy.rule import ORDERS
from lazyq_torch.matchers import kernels
from lazyq_torch.matchers.kernels import HEAP_MAX_WIDTH, _as_queries, _parts, pack

AGGREGATIONS = {"min": 1, "mean": 2, "max": 3}
"""The aggregations :class:`LazyKernel` computes in the kernel (codes of ``lq_lazy_sets``)."""
CSRC = Path(__file__).resolve().parent / "csrc"
"""The C file of the decision (``decision.c``)."""
ORDER_MEAN = 8
"""Added to an aggregation's code for the ``"mean"`` order (``decision.c``)."""

_SIGNATURES = {
    **kernels.SIGNATURES,
    "lq_lazy_sets": "p i i p p p p i i i i u u i u u i p p p i p p p p p p i i",
}
_LIBRARY = native.Library(
    "lazyq_decision",
    [CSRC / "decision.c", kernels.CSRC / "knn.c"],
    signatures=_SIGNATURES,
    include_dirs=[kernels.CSRC],
    fallback="the compiled lazy-Q decision is unavailable",
)

# The decision library (built on first use; None / False where disabled or unbuildable) and its SIMD path.
library = _LIBRARY.get
available = _LIBRARY.available
simd_path = _LIBRARY.simd_path


class LazyKernel:
    """A frozen memory prepared for the one-call lazy-Q decision (``lq_lazy_sets``), checked once.

    Args:
        situations: (N, D) memory situations.
        weighted_actions: (N, 2) the memory's weighted actions y.
        utilities: optional (N,) utilities, for the aggregation in the kernel.
        neighbours: optional (N, k) int64, for each entry e some k distinct entries (near ones make
            the scans cheap, any give exact results) whose distances to a query key ``[s, y_e]``
            bound that key's k-th distance; ``-1`` anywhere in a row: no bound for it.
    """

    def __init__(
        self,
        situations: Tensor,
        weighted_actions: Tensor,
        utilities: Tensor | None = None,
        neighbours: Tensor | None = None,
    ) -> None:
        situations = situations.detach().to("cpu", torch.float32).contiguous()
        self.n_keys, self.dim = situations.shape
        self.packed = pack(situations)
        # per block of 16, the components some of its keys use (the situation distances skip the rest)
        self.block_columns = None
        lib = library()
        if lib is not None and self.dim <= 64:
            blocks = self.packed.shape[0]
            self.block_columns = torch.empty(blocks, dtype=torch.int64)
            status = lib.lq_block_columns(self.packed.data_ptr(), self.dim, blocks, self.block_columns.data_ptr())
            native.check(status, "lq_block_columns")
        self.actions = weighted_actions.detach().to("cpu", torch.float32).contiguous()
        if tuple(self.actions.shape) != (self.n_keys, 2):
            raise ValueError(f"weighted_actions must have shape (N, 2) = {(self.n_keys, 2)}")
        self.columns = self.actions.t().contiguous()
        self.utilities = None if utilities is None else self._checked_utilities(utilities)
        self.neighbours = None
        if neighbours is not None:
            neighbours = neighbours.detach().to("cpu", torch.int64).contiguous()
            if neighbours.ndim != 2 or neighbours.shape[0] != self.n_keys:
                raise ValueError(
                    f"neighbours must have shape (N, k) with N = {self.n_keys}, got {tuple(neighbours.shape)}"
                )
            if self.n_keys and not bool(((neighbours >= -1) & (neighbours < self.n_keys)).all()):
                raise ValueError("neighbours must hold entry indices in [0, N) or -1")
            self.neighbours = neighbours
        self._frozen()

    def _frozen(self) -> None:
        # The addresses of the frozen tensors, for the per-step calls (the tensors live as long as self).
        self._pointers = tuple(
            None if t is None else t.data_ptr()
            for t in (self.packed, self.actions, self.columns, self.neighbours, self.utilities, self.block_columns)
        )
        self._checked_table: tuple[Tensor, int] | None = None  # the last action table checked, for its width

    def _checked_utilities(self, utilities: Tensor) -> Tensor:
        utilities = utilities.detach().to("cpu", torch.float32).contiguous()
        if tuple(utilities.shape) != (self.n_keys,):
            raise ValueError(f"utilities must have shape (N,) = ({self.n_keys},)")
        if not all_finite(utilities):
            raise ValueError("utilities must be finite (got NaN or inf)")
        return utilities

    def with_utilities(self, utilities: Tensor) -> "LazyKernel":
        """The same prepared memory (shared, not rebuilt) with other utilities (N,), checked."""
        other = copy.copy(self)
        other.utilities = self._checked_utilities(utilities)
        other._frozen()
        return other

    def search(
        self,
        queries: Tensor,
        n_candidates: int,
        set_size: int,
        *,
        candidate_rule: tuple[str, tuple[int, int]],
        key_rule: tuple[str, tuple[int, int]],
        aggregation: str | None = None,
        order: str = "nearest",
        n_threads: int | None = None,
        grid: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
        """Both searches of a lazy-Q decision in one call, ties broken as the matchers break them.

        Candidates: the K nearest entries of each situation; similar sets: for each (robot,
        candidate c) the k nearest entries to the key ``[s, y_max(c, 0)]`` in the key space
        ``[s_i, y_i]``, each search's ties as :func:`~lazyq_torch.matchers.ties.search_with_ties`
        breaks them (key rows numbered ``b K + c``).

        Args:
            queries: (B, D) situations s.
            n_candidates, set_size: K, k in [1, :data:`~lazyq_torch.matchers.kernels.HEAP_MAX_WIDTH`)
                (the neighbours, if any, must have k columns).
            candidate_rule, key_rule: ``(tie_break, seeds)`` of each search (seeds of
                :func:`~lazyq_torch.matchers.ties.draw_tie_seeds`; ignored for ``"index"``).
            aggregation: ``"min"``, ``"mean"`` or ``"max"`` to also compute the bounds and the
                comparator's choice (needs the utilities).
            order: the comparator's order among equal bounds (:func:`lazyq_torch.lazy.rule.compare`).
            grid: (K, 2) weighted actions proposed to every robot instead of the memory's, in an
                order per robot drawn by ``candidate_rule`` (:func:`lazyq_torch.lazy.candidates.grid_order`);
                candidates are then grid rows.

        Returns:
            candidates (B, K) and similar (B, K, k) int64 entry indices, padded with -1; with an
            aggregation, the bounds (B, K) float32 (``-inf`` for padding) and best (B,) int64,
            the first candidate of the greatest bound; else None, None.
        """
        queries = _as_queries(queries, self.dim)
        n_queries = queries.shape[0]
        K, k, code = self._check_call(n_candidates, set_size, aggregation, order)
        table, n_actions = self._grid(grid, K)
        candidates = torch.empty((n_queries, K), dtype=torch.int64)
        similar = torch.empty((n_queries, K, k), dtype=torch.int64)
        bounds = torch.empty((n_queries, K), dtype=torch.float32) if code else None
        best = torch.empty(n_queries, dtype=torch.int64) if code else None
        if n_queries == 0:
            return candidates, similar, bounds, best

        def task(start: int, stop: int) -> None:
            scored = (bounds[start:].data_ptr(), best[start:].data_ptr()) if code else (None, None)
            outputs = (candidates[start:].data_ptr(), similar[start:].data_ptr(), *scored, None, None)
            rows = (queries[start:stop].data_ptr(), stop - start, start)
            self._lazy_sets(rows, outputs, (K, k, code), (table, n_actions), (candidate_rule, key_rule))

        native.run_parallel(task, n_queries, self.parts(n_queries, K, n_threads))
        return candidates, similar, bounds, best

    def _lazy_sets(self, rows: tuple, outputs: tuple, widths: tuple, grid: tuple, rules: tuple) -> None:
        """One ``lq_lazy_sets`` call. rows: the queries' address, their count, the first one's row;
        outputs: candidates, similar, bounds, best, action_table, chosen (addresses or None);
        widths: :meth:`_check_call`'s; grid: :meth:`_grid`'s; rules: the candidate and key rules."""
        (queries, n_queries, row0), (K, k, code), (table, n_actions) = rows, widths, grid
        (candidate_tie, (ca, cb)), (key_tie, (ka, kb)) = rules
        candidates, similar, bounds, best, action_table, chosen = outputs
        packed, actions, columns, neighbours, utilities, block_columns = self._pointers
        if n_actions >= 0:  # a grid: its actions, no neighbour bound (that bounds memory entries' keys)
            actions, neighbours = table.data_ptr(), None
        status = library().lq_lazy_sets(
            queries,
            n_queries,
            self.dim,
            packed,
            actions,
            columns,
            neighbours,
            self.n_keys,
            K,
            k,
            int(candidate_tie == "random"),
            ca,
            cb,
            int(key_tie == "random"),
            ka,
            kb,
            row0,
            candidates,
            similar,
            utilities,
            code,
            bounds,
            best,
            action_table,
            chosen,
            block_columns,
            None,
            n_actions,
            int(n_actions >= 0),
        )
        if status == -2:
            raise ValueError("queries must be finite (got NaN or inf)")
        native.check(status, "lq_lazy_sets")

    def _check_call(
        self, n_candidates: int, set_size: int, aggregation: str | None, order: str = "nearest"
    ) -> tuple[int, int, int]:
        """K, k and the aggregation's code (0: none; + ORDER_MEAN for ``"mean"``), or ``ValueError``."""
        K, k = int(n_candidates), int(set_size)
        if not (1 <= K < HEAP_MAX_WIDTH and 1 <= k < HEAP_MAX_WIDTH):
            raise ValueError(f"n_candidates and set_size must be in [1, {HEAP_MAX_WIDTH - 1}], got {K} and {k}")
        if self.neighbours is not None and self.neighbours.shape[1] != k:
            raise ValueError(f"the neighbours have {self.neighbours.shape[1]} columns, set_size is {k}")
        if aggregation is None:
            return K, k, 0
        if aggregation not in AGGREGATIONS or self.utilities is None:
            raise ValueError(f"aggregation must be one of {tuple(AGGREGATIONS)} with utilities, got {aggregation!r}")
        if order not in ORDERS:
            raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
        return K, k, AGGREGATIONS[aggregation] | (ORDER_MEAN if order == "mean" else 0)

    def _grid(self, grid: Tensor | None, K: int) -> tuple[Tensor, int]:
        """The candidates' weighted actions and their count: the grid's (checked), or the memory's and -1."""
        if grid is None:
            return self.actions, -1
        table = grid.detach().to("cpu", torch.float32).contiguous()
        if table.ndim != 2 or table.shape[1] != 2 or table.shape[0] < 1 or not all_finite(table):
            raise ValueError(f"grid must be finite, of shape (G, 2), got {tuple(table.shape)}")
        if table.shape[0] != K:
            raise ValueError(f"a grid of {table.shape[0]} actions needs n_candidates = {table.shape[0]}, got {K}")
        return table, int(table.shape[0])

    def parts(self, n_queries: int, n_candidates: int, n_threads: int | None = None) -> int:
        """How many threads :meth:`search` splits a batch over (1: one call, as :meth:`choose` makes)."""
        work = self.n_keys * n_queries * (self.dim + 4 * int(n_candidates))
        return _parts(work, max(int(n_queries), 1), n_threads)

    def choose(
        self,
        queries: Tensor,
        n_candidates: int,
        set_size: int,
        *,
        candidate_rule: tuple[str, tuple[int, int]],
        key_rule: tuple[str, tuple[int, int]],
        aggregation: str,
        action_table: Tensor,
        order: str = "nearest",
        grid: Tensor | None = None,
    ) -> Tensor:
        """Only the decision of :meth:`search` with an aggregation, ``action_table[candidates[b,
        best[b]].clamp(min=0)]`` (B, 2), gathered in the same one-thread call (the per-step path of
        ``LazyQPolicy.act``); with ``"min"`` the scans that cannot beat the best bound are skipped.

        Args:
            queries: (B, D) float32 CPU, contiguous (not copied: checked for finiteness in the call).
            action_table: (N, 2) float32 CPU contiguous, e.g. the memory's (unweighted) actions;
                with a grid, (G, 2): the rows the chosen candidates index.
            grid: as :meth:`search`.
        """
        n_queries = queries.shape[0]
        if aggregation is None:
            raise ValueError(f"aggregation must be one of {tuple(AGGREGATIONS)} with utilities, got None")
        K, k, code = self._check_call(n_candidates, set_size, aggregation, order)
        if not (_cpu_float32(queries) and queries.ndim == 2 and queries.shape[1] == self.dim):
            raise ValueError(f"queries must be a contiguous float32 CPU tensor of shape (B, {self.dim})")
        table, n_actions = self._grid(grid, K)
        width = self.n_keys if n_actions < 0 else n_actions
        if self._checked_table is None or action_table is not self._checked_table[0] or width != self._checked_table[1]:
            if not (_cpu_float32(action_table) and tuple(action_table.shape) == (width, 2)):
                raise ValueError(f"action_table must be a contiguous float32 tensor of shape ({width}, 2)")
            self._checked_table = (action_table, width)
        chosen = torch.empty((n_queries, 2), dtype=torch.float32)
        if n_queries == 0:
            return chosen
        outputs = (None, None, None, None, action_table.data_ptr(), chosen.data_ptr())
        self._lazy_sets(
            (queries.data_ptr(), n_queries, 0), outputs, (K, k, code), (table, n_actions), (candidate_rule, key_rule)
        )
        return chosen


def _cpu_float32(tensor: Tensor) -> bool:
    return tensor.dtype == torch.float32 and tensor.device.type == "cpu" and tensor.is_contiguous()


def lazy_sets(
    queries: Tensor,
    situations: Tensor,
    weighted_actions: Tensor,
    n_candidates: int,
    set_size: int,
    *,
    candidate_rule: tuple[str, tuple[int, int]],
    key_rule: tuple[str, tuple[int, int]],
    neighbours: Tensor | None = None,
    n_threads: int | None = None,
) -> tuple[Tensor, Tensor]:
    """:meth:`LazyKernel.search` of a memory prepared for this one call: (candidates, similar)."""
    kernel = LazyKernel(situations, weighted_actions, neighbours=neighbours)
    candidates, similar, _, _ = kernel.search(
        queries, n_candidates, set_size, candidate_rule=candidate_rule, key_rule=key_rule, n_threads=n_threads
    )
    return candidates, similar


__all__ = ["AGGREGATIONS", "HEAP_MAX_WIDTH", "LazyKernel", "available", "lazy_sets", "library", "simd_path"]
