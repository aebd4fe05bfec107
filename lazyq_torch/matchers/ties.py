"""Tie-breaking shared by every matcher backend: a backend's exact top-k (its ``raw_search``)
made into the matcher contract, ties broken per query by the rule of docs/design.md §7.3."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Optional

import torch
from torch import Tensor

from lazyq_torch.hashing import counter_hash
from lazyq_torch.matchers import kernel_ties, kernels

TIE_BREAKS = ("random", "index")
"""Accepted values of a matcher's ``tie_break``."""

DEFAULT_MAX_BLOCK_BYTES = 256 * 2**20
"""Default memory budget of one block of distances or of candidates (256 MiB)."""

RawSearch = Callable[[Tensor, int], tuple[Tensor, Tensor]]
"""``raw_search(queries (B, D) float32, width) -> (distances (B, width), indices (B, width))``:
an exact top-``width`` (for the backend's own candidate set), rows ascending, ties in any order,
padded with ``+inf`` / ``-1``; ``1 <= width <= ntotal``."""

TieSeeds = tuple[int, int]
"""The two 32-bit seeds of one search call's tie keys (:func:`draw_tie_seeds`)."""

# Bytes per candidate entry held while resolving ties: distance, index, key and the sort buffers.
_BYTES_PER_CANDIDATE = 4 + 8 + 8 + 8 + 8

_MIN_RESEARCH_WIDTH = 256  # the first width of a re-search (docs/design.md §7.3)


def check_tie_break(tie_break: str) -> str:
    """Return ``tie_break`` or raise ``ValueError`` if it is not one of :data:`TIE_BREAKS`."""
    if tie_break not in TIE_BREAKS:
        raise ValueError(f"tie_break must be one of {TIE_BREAKS}, got {tie_break!r}")
    return tie_break


def draw_tie_seeds(generator: torch.Generator, out: Optional[Tensor] = None) -> TieSeeds:
    """The seeds of one search call: one draw of two 32-bit integers from ``generator``, whatever
    the data. ``out``: an int64 tensor (2,) on the generator's device to draw into (the same numbers)."""
    if out is None:
        out = torch.empty(2, dtype=torch.int64, device=generator.device)
    first, second = out.random_(0, 2**32, generator=generator).tolist()
    return int(first), int(second)


def tie_keys(seeds: TieSeeds, rows: Tensor, indices: Tensor) -> Tensor:
    """Tie keys (R, L) int64 in [0, 2**63) (docs/design.md §7.3) of entries ``indices`` (R, L) for
    rows ``rows`` (R,), both taken modulo 2**32 (padding ``-1`` gets a key like any index)."""
    device = indices.device
    rows = rows.to(device=device, dtype=torch.int64)[:, None]
    indices = indices.to(torch.int64)
    high = counter_hash(seeds[0], rows, indices, device=device)
    low = counter_hash(seeds[1], rows, indices, device=device)
    return (high.to(device) << 31) | (low.to(device) >> 1)


def order_rows(
    distances: Tensor, indices: Tensor, tie_break: str, seeds: Optional[TieSeeds] = None, rows: Optional[Tensor] = None
) -> tuple[Tensor, Tensor]:
    """Rows (R, L) sorted by (distance, key, index) (``"random"``: the keys from ``seeds`` and the
    rows' numbers (R,) ``rows`` in the search call) or (distance, index) (``"index"``)."""
    permutation = indices.argsort(dim=1, stable=True)
    distances, indices = distances.gather(1, permutation), indices.gather(1, permutation)
    if tie_break == "random":
        if seeds is None or rows is None:
            raise ValueError("random tie-breaking needs the call's seeds and the row numbers")
        permutation = tie_keys(seeds, rows, indices).argsort(dim=1, stable=True)
        distances, indices = distances.gather(1, permutation), indices.gather(1, permutation)
    distances, order = distances.sort(dim=1, stable=True)
    return distances, indices.gather(1, order)


def search_with_ties(
    raw_search: RawSearch,
    queries: Tensor,
    k: int,
    ntotal: int,
    *,
    tie_break: str,
    generator: torch.Generator,
    max_bytes: int = DEFAULT_MAX_BLOCK_BYTES,
    seeds: Optional[TieSeeds] = None,
    row_ids: Optional[Tensor] = None,
) -> tuple[Tensor, Tensor]:
    """Top-k search with ties broken per query (docs/design.md §7.3).

    Args:
        raw_search: the backend's exact top-width search (:data:`RawSearch`).
        queries: (B, D) float32, B >= 1, already validated.
        k: number of neighbours, >= 1; ntotal: N, the number of keys, >= 1.
        tie_break: ``"random"`` or ``"index"``.
        generator: source of the call's tie seeds (``"random"``: one draw per call).
        max_bytes: memory budget for the candidates of one re-search chunk.
        seeds, row_ids: to compute some rows of another call: that call's seeds (then nothing is
            drawn) and (B,) the queries' row numbers in it (default ``0..B-1``).

    Returns:
        distances (B, k) float32 ascending and indices (B, k) int64, padded with ``+inf`` / ``-1``
        past the available results, on the device ``raw_search`` returned.
    """
    if tie_break == "random" and seeds is None:
        seeds = draw_tie_seeds(generator)

    def numbers(rows: Tensor) -> Tensor:  # the rows' numbers in the call their tie keys belong to
        return rows if row_ids is None else row_ids.to(rows.device)[rows]

    width = min(k + 1, ntotal)
    distances, indices = raw_search(queries, width)
    flagged, flags = _tie_flags(distances, min(k, width))
    if flagged == 0:  # continuous data on CPU: no ties, nothing else runs
        return kernels._padded(distances[:, :k].contiguous(), indices[:, :k].contiguous(), k)
    first_distances, first_indices = distances, indices
    distances, indices = distances[:, :k].clone(), indices[:, :k].clone()
    if flags is None:  # the tests of tie_flags in torch
        runs = ((distances[:, 1:] == distances[:, :-1]) & torch.isfinite(distances[:, 1:])).any(dim=1)
        kth = distances[:, -1]
        boundary = (first_distances[:, -1] == kth) & torch.isfinite(kth) if width > k else torch.zeros_like(runs)
    else:
        runs, boundary = (flags & 1).bool(), (flags & 2).bool()
    # Equal-distance runs inside rows that need no more candidates: reorder only those rows.
    rows = (runs & ~boundary).nonzero().squeeze(1)
    if rows.numel():
        distances[rows], indices[rows] = order_rows(distances[rows], indices[rows], tie_break, seeds, numbers(rows))

    rows = boundary.nonzero().squeeze(1)
    if rows.numel():
        for chunk_rows, owner, list_distances, list_indices in _tied_candidates(
            raw_search, queries, rows, first_distances[rows], first_indices[rows], k, ntotal, max_bytes
        ):
            distances[chunk_rows], indices[chunk_rows] = _select_at_boundary(
                list_distances, list_indices, owner, numbers(chunk_rows), k, tie_break, seeds, max_bytes, ntotal
            )

    return kernels._padded(distances, indices, k)


def _tie_flags(distances: Tensor, k: int) -> tuple[int, Optional[Tensor]]:
    """:func:`~lazyq_torch.matchers.kernel_ties.tie_flags` for CPU results where the kernels build, else (-1, None)."""
    if distances.device.type != "cpu" or distances.dtype != torch.float32 or not kernels.available():
        return -1, None
    return kernel_ties.tie_flags(distances.contiguous(), k)


_DENSE_LIST_SHARE = 16
"""A tie list of at least 1/16 of the keys (the "nothing sensed" queries of a memory tie with all
its empty situations) is selected from dense rows by the compiled pass, not sorted per row."""


def _select_at_boundary(
    distances: Tensor,
    indices: Tensor,
    owner: Tensor,
    rows: Tensor,
    k: int,
    tie_break: str,
    seeds: Optional[TieSeeds],
    max_bytes: int,
    ntotal: Optional[int] = None,
) -> tuple[Tensor, Tensor]:
    """Each row's first k (R, k) of its candidate list by the tie rule.

    Args:
        distances, indices: (U, L) ascending candidate lists of U distinct queries, each holding
            every entry at a distance <= its k-th (which ties with the (k+1)-th).
        owner: (R,) each row's list; rows: (R,) the rows' numbers in the search call.
        ntotal: the number of keys (lets a wide list be selected from dense rows on CPU).
    """
    if tie_break == "index":
        distances, indices = order_rows(distances, indices, tie_break)
        return distances[owner, :k], indices[owner, :k]
    width = distances.shape[1]
    if (
        ntotal is not None
        and distances.device.type == "cpu"
        and distances.dtype == torch.float32
        and _DENSE_LIST_SHARE * width >= ntotal
        and kernels.available()
    ):
        # The chunk's lists scattered into dense rows over every key, +inf off the list (never
        # selected: the k-th distance is finite), then the compiled tie selection. A chunk of c
        # rows holds c lists' dense rows and their gather in row order (4 N bytes a row each) and
        # the lists' entries (12 L bytes a list): c (8 N + 12 L) <= max_bytes.
        chunk = max(1, max_bytes // (8 * ntotal + 12 * width))
        rows = rows.to(torch.int64).contiguous()

        def select(start: int, stop: int) -> tuple[Tensor, Tensor]:
            lists, inverse = owner[start:stop].unique(return_inverse=True)
            list_indices, list_distances = indices[lists], distances[lists]
            on_list = list_indices >= 0
            dense = torch.full((lists.numel(), ntotal), float("inf"), dtype=torch.float32)
            dense[torch.arange(lists.numel())[:, None].expand_as(list_indices)[on_list], list_indices[on_list]] = (
                list_distances[on_list]
            )
            return kernel_ties.select_ties(dense[inverse].contiguous(), k, "random", seeds, rows[start:stop])

    else:  # each row orders its own copy of its list by its own keys
        chunk = max(1, max_bytes // (_BYTES_PER_CANDIDATE * width))

        def select(start: int, stop: int) -> tuple[Tensor, Tensor]:
            lists = owner[start:stop]
            chunk_d, chunk_i = order_rows(distances[lists], indices[lists], tie_break, seeds, rows[start:stop])
            return chunk_d[:, :k].clone(), chunk_i[:, :k].clone()  # copies: views keep the (chunk, L) lists alive

    parts = [select(start, start + chunk) for start in range(0, owner.numel(), chunk)]
    return torch.cat([d for d, _ in parts]), torch.cat([i for _, i in parts])


def _unique_rows(rows: Tensor) -> tuple[Tensor, Tensor]:
    """``torch.unique(rows, dim=0, return_inverse=True)``, on CPU by the compiled kernel where it builds."""
    if rows.device.type == "cpu" and rows.dtype == torch.float32 and kernels.available():
        return kernels.unique_rows_sorted(rows)
    return torch.unique(rows, dim=0, return_inverse=True)


def _tied_candidates(
    raw_search: RawSearch,
    queries: Tensor,
    rows: Tensor,
    first_distances: Tensor,
    first_indices: Tensor,
    k: int,
    ntotal: int,
    max_bytes: int,
) -> Iterator[tuple[Tensor, Tensor, Tensor, Tensor]]:
    """Yield ``(rows_chunk (R,), owner (R,), distances (U, L), indices (U, L))``: ascending candidate
    lists holding every entry at a distance <= their query's k-th (padded with ``+inf`` / ``-1``) and
    each row's list; ``first_*``: the rows' first search results, of width k + 1."""
    width = first_distances.shape[1]
    if width >= ntotal:  # the first search already returned every key
        yield rows, torch.arange(rows.numel(), device=rows.device), first_distances, first_indices
        return
    # All "nothing sensed" robots of a step ask the same query: search each distinct one once.
    unique_queries, inverse = _unique_rows(queries[rows.to(queries.device)])
    inverse = inverse.to(rows.device)
    n_unique = unique_queries.shape[0]
    pending = torch.arange(n_unique, device=queries.device)
    while pending.numel():
        # Grow fast (a re-search of the few distinct tied queries is cheap); within 4x of N take all.
        width = max(4 * width, _MIN_RESEARCH_WIDTH)
        width = ntotal if 4 * width >= ntotal else width
        chunk = max(1, max_bytes // (_BYTES_PER_CANDIDATE * width))
        still_pending = []
        for start in range(0, pending.numel(), chunk):
            ids = pending[start : start + chunk]
            distances, indices = raw_search(unique_queries[ids], width)
            kth = distances[:, k - 1 : k]
            # +inf padding counts as "farther", so a backend that ran out of candidates stops too.
            complete = (distances[:, -1] > kth[:, 0]) | (width >= ntotal)
            # Rows are ascending, so the entries <= the k-th distance are a prefix.
            keep = int((distances <= kth).sum(dim=1).max())
            distances, indices = distances[:, :keep], indices[:, :keep]
            still_pending.append(ids[complete.to(ids.device).logical_not()])
            done = complete.nonzero().squeeze(1)
            if done.numel():
                # Which rows ask one of the distinct queries just completed, and which list is theirs.
                position = torch.full((n_unique,), -1, dtype=torch.long, device=rows.device)
                position[ids[done.to(ids.device)].to(rows.device)] = torch.arange(done.numel(), device=rows.device)
                owner = position[inverse]
                members = (owner >= 0).nonzero().squeeze(1)
                yield rows[members], owner[members].to(distances.device), distances[done], indices[done]
        pending = torch.cat(still_pending)
