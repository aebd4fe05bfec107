"""The matchers' tie rule in compiled code (docs/design.md §7.3): bindings of ``knn.c``'s tie selections,
the results of :func:`~lazyq_torch.matchers.ties.search_with_ties`; each needs
:func:`lazyq_torch.matchers.kernels.available`."""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from torch import Tensor

from lazyq_torch import native
from lazyq_torch.matchers.kernels import SORTED_LIST_WIDTH, _call, library


def tie_flags(distances: Tensor, k: int) -> tuple[int, Tensor]:
    """Which rows of top-w results (B, w) ascending, CPU float32 contiguous, need tie-breaking:
    (the number of such rows, flags (B,) uint8: 2 when the k-th distance is finite and equals
    the (k+1)-th, | 1 when two neighbouring finite distances among the first k are equal)."""
    flags = torch.empty(distances.shape[0], dtype=torch.uint8)
    return int(_call("lq_tie_flags", distances, distances.shape[0], distances.shape[1], k, flags)), flags


def select_ties(
    distances: Tensor, width: int, tie_break: str, seeds: Optional[tuple[int, int]], rows: Tensor
) -> tuple[Tensor, Tensor]:
    """Each row's first ``width`` entries of a full distance matrix by the matchers' tie rule.

    Args:
        distances: (B, N) CPU float32 contiguous, finite: every key's distance to each query.
        width: >= 1; past N the rows are padded with ``+inf`` / ``-1``.
        tie_break: ``"random"`` (by (distance, key, index), the tie keys from ``seeds`` and the
            row numbers ``rows``) or ``"index"`` (by (distance, index)).
        rows: (B,) int64, the rows' numbers in their search call.

    Returns:
        distances (B, width) float32 and indices (B, width) int64, as
        :func:`~lazyq_torch.matchers.ties.search_with_ties` returns them for these distances.
    """
    n_rows, n_keys = distances.shape
    random = tie_break == "random"
    sa, sb = seeds if random else (0, 0)
    if rows.dtype != torch.int64 or not rows.is_contiguous():
        rows = rows.to(torch.int64).contiguous()
    out_d = torch.empty((n_rows, width), dtype=torch.float32)
    out_i = torch.empty((n_rows, width), dtype=torch.int64)
    _call("lq_select_ties", distances, n_rows, n_keys, width, int(random), sa, sb, rows, out_d, out_i)
    return out_d, out_i


SMALL_SEARCH_WIDTH = SORTED_LIST_WIDTH - 1
"""Largest k of :func:`search_ties` (its k + 1 fit the sorted lists)."""


def search_ties(
    queries: Tensor,
    packed: Tensor,
    n_keys: int,
    k: int,
    columns: Optional[Tensor],
    tie_break: str,
    seeds: Optional[tuple[int, int]],
    rows: Optional[Tensor] = None,
) -> Optional[tuple[Tensor, Tensor]]:
    """A whole ``Matcher.search`` of a few queries in one compiled call (C ``lq_search_ties``): the
    top k + 1 by the fused scan, rows with a tie (:func:`tie_flags`) selected again from all their
    distances (:func:`select_ties`); the results of :func:`~lazyq_torch.matchers.ties.search_with_ties`.

    Args:
        queries: (B, D) CPU float32 contiguous.
        packed, n_keys, columns: the keys (:func:`~lazyq_torch.matchers.kernels.pack`, N,
            :func:`~lazyq_torch.matchers.kernels.sparse_columns` or None).
        k: 1 <= k <= :data:`SMALL_SEARCH_WIDTH`.
        tie_break, seeds, rows: the tie rule, the call's seeds and the rows' numbers (None: 0 .. B-1).
            For ``"random"``, seeds may be a callable that draws them: it is called only once the
            queries are known to be finite (a refused call draws nothing), and only the rows that
            need tie keys are searched again with them.

    Returns:
        (distances (B, k), indices (B, k)), or None when a query is not finite (the caller
        raises its own message).
    """
    lib = library()
    n_rows = queries.shape[0]
    random = tie_break == "random"
    deferred = random and callable(seeds)
    sa, sb = seeds if random and not deferred else (0, 0)
    # numpy allocates a small output in a third less time than torch.empty (a per-step call)
    out_d = torch.from_numpy(np.empty((n_rows, k), np.float32))
    out_i = torch.from_numpy(np.empty((n_rows, k), np.int64))
    if rows is not None and (rows.dtype != torch.int64 or not rows.is_contiguous()):
        rows = rows.to(torch.int64).contiguous()
    status = lib.lq_search_ties(
        queries.data_ptr(),
        n_rows,
        queries.shape[1],
        packed.data_ptr(),
        n_keys,
        None if columns is None else columns.data_ptr(),
        k,
        2 if deferred else int(random),
        sa,
        sb,
        None if rows is None else rows.data_ptr(),
        out_d.data_ptr(),
        out_i.data_ptr(),
    )
    if status == -2:
        return None
    native.check(min(status, 0), "lq_search_ties")
    if deferred:  # the call's draw, then the rows marked for their tie keys (lq_search_ties mode 2)
        drawn = seeds()
        if status:
            again = (out_i[:, 0] == -2).nonzero().squeeze(1)
            numbers = again if rows is None else rows[again]
            out_d[again], out_i[again] = search_ties(
                queries[again].contiguous(), packed, n_keys, k, columns, "random", drawn, numbers.contiguous()
            )
    return out_d, out_i


__all__ = ["SMALL_SEARCH_WIDTH", "search_ties", "select_ties", "tie_flags"]
