"""Tie-breaking shared by every matcher backend (docs/design.md §4).

Sensor situations are often exactly equal (every "nothing sensed" situation is the zero
vector), so which of several equidistant memory entries a query gets decides what a lazy
learner does. A backend only has to return *some* exact top-k (its ``raw_search``); this module
turns that into the matcher contract:

* ``"random"``: each search call draws one pair of 32-bit seeds from the generator; row ``r`` of
  the call gives entry ``i`` the 63-bit tie key
  ``key(r, i) = counter_hash(seed_a, r, i) << 31 | counter_hash(seed_b, r, i) >> 1``
  (:func:`lazyq_torch.hashing.counter_hash`), and returns the first k entries by
  ``(distance, key, index)``. Among entries of equal distance the keys are an independent
  random permutation per row, so when more entries than fit tie with the k-th distance the
  returned ones are a uniform random subset of them, drawn independently per query, and
  entries of equal distance appear in uniformly random order.
* ``"index"``: ties go to the lower index, rows are ordered by (distance, index).

Because a row's result is a pure function of (its distances, its row number, the call's seeds),
a compiled kernel can reproduce it exactly (``LazyQPolicy``'s fused decision does, in one call).

Algorithm: search k + 1 and look for a tie between the k-th and (k+1)-th distances. Rows without
one (the common case on continuous data) only have their equal-distance runs reordered. Rows with
one are searched again with a growing width (at least 256, then x4, the whole database once
that is within 4x) until every entry at the k-th distance is in the list; then each row keeps its first k of
that list by ``(distance, key, index)``. Identical queries among the tied rows are searched
once: all the "nothing sensed" robots of a step share one re-search, yet each gets its own keys.

Equal distances are exact float comparisons of what the backend computed, so backends must give
bit-equal distances to bit-equal keys (``torch.cdist(p=1)`` and FAISS ``METRIC_L1`` both do).
"""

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

# Bytes per candidate entry held while resolving ties: float32 distance + int64 index + int64 key,
# plus the sort buffers.
_BYTES_PER_CANDIDATE = 4 + 8 + 8 + 8 + 8

# First width of a re-search; it then grows 4x per round until the tied entries all fit.
_MIN_RESEARCH_WIDTH = 256


def check_tie_break(tie_break: str) -> str:
    """Return ``tie_break`` or raise ``ValueError`` if it is not one of :data:`TIE_BREAKS`."""
    if tie_break not in TIE_BREAKS:
        raise ValueError(f"tie_break must be one of {TIE_BREAKS}, got {tie_break!r}")
    return tie_break


def draw_tie_seeds(generator: torch.Generator, out: Optional[Tensor] = None) -> TieSeeds:
    """The seeds of one search call: two 32-bit integers drawn from ``generator`` (one draw of
    shape (2,), whatever the data, so the generator's state after a call never depends on it).

    ``out``: an int64 tensor of shape (2,) on the generator's device to draw into (the same
    numbers as ``torch.randint``, without allocating one per call).
    """
    if out is None:
        out = torch.empty(2, dtype=torch.int64, device=generator.device)
    first, second = out.random_(0, 2**32, generator=generator).tolist()
    return int(first), int(second)


def tie_keys(seeds: TieSeeds, rows: Tensor, indices: Tensor) -> Tensor:
    """Tie keys (R, L) int64 in [0, 2**63) of entries ``indices`` (R, L) for rows ``rows`` (R,).

    ``key = counter_hash(seed_a, row, index) << 31 | counter_hash(seed_b, row, index) >> 1``;
    rows and indices are taken modulo 2**32 (padding ``-1`` gets a key like any index).
    """
    device = indices.device
    rows = rows.to(device=device, dtype=torch.int64)[:, None]
    indices = indices.to(torch.int64)
    high = counter_hash(seeds[0], rows, indices, device=device)
    low = counter_hash(seeds[1], rows, indices, device=device)
    return (high.to(device) << 31) | (low.to(device) >> 1)


def order_rows(
    distances: Tensor, indices: Tensor, tie_break: str, seeds: Optional[TieSeeds] = None, rows: Optional[Tensor] = None
) -> tuple[Tensor, Tensor]:
    """Sort each row by (distance, key, index) (``"random"``) or (distance, index) (``"index"``).

    Args:
        distances: (R, L) float32.
        indices: (R, L) int64 (padding ``-1`` with distance ``+inf`` stays last).
        tie_break: ``"random"`` or ``"index"``.
        seeds: the call's :func:`draw_tie_seeds` (``"random"``).
        rows: (R,) the rows' numbers in the search call (``"random"``).

    Returns:
        (distances (R, L), indices (R, L)) reordered.
    """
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
    """Top-k search with ties broken per query (see the module docstring).

    Args:
        raw_search: the backend's exact top-width search (:data:`RawSearch`).
        queries: (B, D) float32, B >= 1, already validated.
        k: number of neighbours, >= 1.
        ntotal: N, number of keys in the backend, >= 1.
        tie_break: ``"random"`` or ``"index"``.
        generator: source of the call's tie seeds (``"random"``: one draw per call).
        max_bytes: memory budget for the candidates of one re-search chunk.
        seeds, row_ids: to compute some rows of another call: that call's seeds (then nothing is
            drawn from ``generator``) and (B,) the queries' row numbers in it (default
            ``0..B-1``). A row's result depends only on its distances, its row number and the
            seeds, so these rows equal the other call's.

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
    n_rows = distances.shape[0]
    flagged, flags = _tie_flags(distances, min(k, width))
    if flagged == 0:  # continuous data on CPU: no ties, nothing else runs
        return _padded(distances[:, :k].contiguous(), indices[:, :k].contiguous(), k)
    if width > k:
        if flags is None:
            kth = distances[:, k - 1]
            boundary = (distances[:, k] == kth) & torch.isfinite(kth)
        else:
            boundary = (flags & 2).bool()
        first_distances, first_indices = distances, indices
        distances, indices = distances[:, :k].clone(), indices[:, :k].clone()
    else:
        boundary = torch.zeros(n_rows, dtype=torch.bool, device=distances.device)

    # Equal-distance runs inside rows that need no more candidates: reorder only those rows, so
    # continuous data pays one comparison per entry.
    if flags is None:
        runs = ((distances[:, 1:] == distances[:, :-1]) & torch.isfinite(distances[:, 1:])).any(dim=1)
    else:
        runs = (flags & 1).bool()
    rows = (runs & ~boundary).nonzero().squeeze(1)
    if rows.numel():
        distances[rows], indices[rows] = order_rows(distances[rows], indices[rows], tie_break, seeds, numbers(rows))

    rows = boundary.nonzero().squeeze(1)
    if rows.numel():
        for chunk_rows, owner, candidate_distances, candidate_indices in _tied_candidates(
            raw_search, queries, rows, first_distances[rows], first_indices[rows], k, ntotal, max_bytes
        ):
            distances[chunk_rows], indices[chunk_rows] = _select_at_boundary(
                candidate_distances,
                candidate_indices,
                owner,
                numbers(chunk_rows),
                k,
                tie_break,
                seeds,
                max_bytes,
                ntotal,
            )

    return _padded(distances, indices, k)


def _tie_flags(distances: Tensor, k: int) -> tuple[int, Optional[Tensor]]:
    """(rows flagged, the rows' tie flags) by one C pass (:func:`~lazyq_torch.matchers.kernel_ties.tie_flags`)
    for CPU results where the kernels build, else (-1, None): the torch expressions of
    search_with_ties decide."""
    if distances.device.type != "cpu" or distances.dtype != torch.float32 or not kernels.available():
        return -1, None
    return kernel_ties.tie_flags(distances.contiguous(), k)


def _padded(distances: Tensor, indices: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Rows (R, <= k) padded to k columns with ``+inf`` / ``-1``."""
    if distances.shape[1] < k:
        n_rows, pad = distances.shape[0], k - distances.shape[1]
        distances = torch.cat([distances, distances.new_full((n_rows, pad), float("inf"))], dim=1)
        indices = torch.cat([indices, indices.new_full((n_rows, pad), -1)], dim=1)
    return distances, indices


_DENSE_LIST_SHARE = 16
"""A wide tie list (at least 1/16 of the keys: the "nothing sensed" queries of a memory tie with
all its empty situations) is selected from dense rows by the compiled pass, not sorted per row."""


def _select_dense(
    distances: Tensor,
    indices: Tensor,
    owner: Tensor,
    rows: Tensor,
    k: int,
    seeds: Optional[TieSeeds],
    ntotal: int,
    max_bytes: int,
) -> tuple[Tensor, Tensor]:
    """:func:`_select_at_boundary` (``"random"``, CPU) by the compiled tie selection: each row's
    list scattered into a dense row over every key, ``+inf`` off the list (every entry within the
    k-th distance is on it, and that distance is finite, so no ``+inf`` is selected), a chunk of
    rows within ``max_bytes`` at a time (:func:`~lazyq_torch.matchers.kernel_ties.select_ties`: one
    pass per row instead of a sort of the whole list by each row's keys; the same results).

    A chunk of c rows holds at most c lists' dense rows, their gather in row order (4 N bytes a
    row each) and the lists' entries (12 L bytes a list): c (8 N + 12 L) <= ``max_bytes``."""
    chunk = max(1, max_bytes // (8 * ntotal + 12 * distances.shape[1]))
    rows = rows.to(torch.int64).contiguous()
    out_d, out_i = [], []
    for start in range(0, owner.numel(), chunk):
        lists, inverse = owner[start : start + chunk].unique(return_inverse=True)
        list_indices, list_distances = indices[lists], distances[lists]
        on_list = list_indices >= 0
        dense = torch.full((lists.numel(), ntotal), float("inf"), dtype=torch.float32)
        dense[torch.arange(lists.numel())[:, None].expand_as(list_indices)[on_list], list_indices[on_list]] = (
            list_distances[on_list]
        )
        chunk_d, chunk_i = kernel_ties.select_ties(
            dense[inverse].contiguous(), k, "random", seeds, rows[start : start + chunk]
        )
        out_d.append(chunk_d)
        out_i.append(chunk_i)
    return torch.cat(out_d), torch.cat(out_i)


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
    """Final (R, k) rows from candidate lists shared by several rows.

    Args:
        distances: (U, L) ascending candidates of U distinct queries, holding every entry at a
            distance <= the k-th (the k-th distance ties with the (k+1)-th).
        indices: (U, L) their indices.
        owner: (R,) the candidate list of each row.
        rows: (R,) the rows' numbers in the search call (their tie keys).
        ntotal: the number of keys (lets a wide list be selected from dense rows on CPU).

    Returns:
        (distances (R, k), indices (R, k)): each row's first k of its list by (distance, key,
        index) (``"random"``) or (distance, index) (``"index"``).
    """
    if tie_break == "index":
        distances, indices = order_rows(distances, indices, tie_break)
        return distances[owner, :k], indices[owner, :k]
    if (
        ntotal is not None
        and distances.device.type == "cpu"
        and distances.dtype == torch.float32
        and _DENSE_LIST_SHARE * distances.shape[1] >= ntotal
        and kernels.available()
    ):
        return _select_dense(distances, indices, owner, rows, k, seeds, ntotal, max_bytes)
    # Each row orders its own copy of the list by its own keys, a chunk of rows at a time.
    chunk = max(1, max_bytes // (_BYTES_PER_CANDIDATE * distances.shape[1]))
    out_d, out_i = [], []
    for start in range(0, owner.numel(), chunk):
        lists = owner[start : start + chunk]
        chunk_d, chunk_i = order_rows(distances[lists], indices[lists], tie_break, seeds, rows[start : start + chunk])
        out_d.append(chunk_d[:, :k].clone())  # a copy: a view would keep the whole (chunk, L) list alive
        out_i.append(chunk_i[:, :k].clone())
    return torch.cat(out_d), torch.cat(out_i)


def _unique_rows(rows: Tensor) -> tuple[Tensor, Tensor]:
    """``torch.unique(rows, dim=0, return_inverse=True)``; on CPU by the compiled kernel when it
    builds (same result: torch's CPU ``unique_dim`` compares rows one tensor op at a time)."""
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
    """Yield ``(rows_chunk (R,), owner (R,), distances (U, L), indices (U, L))``: candidate lists
    holding every entry at a distance <= the k-th of their query (ascending, maybe a few farther
    ones, padded with ``+inf`` / ``-1``), and for each row of ``rows_chunk`` the list it owns.
    ``first_*`` are the rows' first search results, of width k + 1."""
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
        # Grow fast: a re-search of the few distinct tied queries is cheap even with a large k;
        # and within 4x of every key, take them all (one round instead of two).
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
