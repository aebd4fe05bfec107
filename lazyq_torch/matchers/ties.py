"""Tie-breaking shared by every matcher backend (DESIGN §4).

Sensor situations are often exactly equal (every "nothing sensed" situation is the zero
vector), so which of several equidistant memory entries a query gets decides what a lazy
learner does. A backend only has to return *some* exact top-k (its ``raw_search``); this module
turns that into the matcher contract:

* ``"random"``: when more entries than fit tie with the k-th distance, the returned ones are a
  uniform random subset of the tied entries, drawn independently per query; within a row,
  entries of equal distance appear in uniformly random order.
* ``"index"``: ties go to the lower index, rows are ordered by (distance, index).

Algorithm: search k + 1 and look for a tie between the k-th and (k+1)-th distances. Rows without
one (the common case on continuous data) only have their equal-distance runs shuffled. Rows with
one are searched again with a growing k (at least 256, then x4) until every entry at the k-th distance is in the list
(or the whole database is); then each row keeps the entries nearer than the k-th distance plus a
uniform random subset of the tied ones (Floyd's sampling, cost O(k^2) per row however many
tie), ordered by (distance, random key).
Identical queries among the tied rows are searched once: all the "nothing sensed" robots of a
step share one re-search, yet each gets its own random subset.

Equal distances are exact float comparisons of what the backend computed, so backends must give
bit-equal distances to bit-equal keys (``torch.cdist(p=1)`` and FAISS ``METRIC_L1`` both do).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch
from torch import Tensor

TIE_BREAKS = ("random", "index")
"""Accepted values of a matcher's ``tie_break``."""

DEFAULT_MAX_BLOCK_BYTES = 256 * 2**20
"""Default memory budget of one block of distances or of candidates (256 MiB)."""

RawSearch = Callable[[Tensor, int], tuple[Tensor, Tensor]]
"""``raw_search(queries (B, D) float32, width) -> (distances (B, width), indices (B, width))``:
an exact top-``width`` (for the backend's own candidate set), rows ascending, ties in any order,
padded with ``+inf`` / ``-1``; ``1 <= width <= ntotal``."""

# Bytes per candidate entry held while resolving ties: float32 distance + int64 index, plus
# the sort buffers of the "index" ordering.
_BYTES_PER_CANDIDATE = 4 + 8 + 8 + 8

# First width of a re-search; it then grows 4x per round until the tied entries all fit.
_MIN_RESEARCH_WIDTH = 256


def check_tie_break(tie_break: str) -> str:
    """Return ``tie_break`` or raise ``ValueError`` if it is not one of :data:`TIE_BREAKS`."""
    if tie_break not in TIE_BREAKS:
        raise ValueError(f"tie_break must be one of {TIE_BREAKS}, got {tie_break!r}")
    return tie_break


def order_rows(distances: Tensor, indices: Tensor, tie_break: str, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Sort each row by (distance, tie key).

    The tie key is a fresh uniform random number per entry (``"random"``) or the index
    (``"index"``); padding (``+inf`` / ``-1``) stays last because the final sort is by distance.

    Args:
        distances: (B, L) float32.
        indices: (B, L) int64.
        tie_break: ``"random"`` or ``"index"``.
        generator: source of the random keys (any device; keys are moved to ``distances``').

    Returns:
        (distances (B, L), indices (B, L)), rows ascending by (distance, key).
    """
    if tie_break == "random":
        # float64 keys: with float32's 24 bits, large tie sets would collide and fall back to
        # whatever order the sort leaves them in.
        keys = torch.rand(distances.shape, generator=generator, device=generator.device, dtype=torch.float64)
        permutation = keys.to(distances.device).argsort(dim=1)
    else:
        permutation = indices.argsort(dim=1)
    distances = distances.gather(1, permutation)
    indices = indices.gather(1, permutation)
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
) -> tuple[Tensor, Tensor]:
    """Top-k search with ties broken per query (see the module docstring).

    Args:
        raw_search: the backend's exact top-width search (:data:`RawSearch`).
        queries: (B, D) float32, B >= 1, already validated.
        k: number of neighbours, >= 1.
        ntotal: N, number of keys in the backend, >= 1.
        tie_break: ``"random"`` or ``"index"``.
        generator: source of the random keys.
        max_bytes: memory budget for the candidates of one re-search chunk.

    Returns:
        distances (B, k) float32 ascending and indices (B, k) int64, padded with ``+inf`` / ``-1``
        past the available results, on the device ``raw_search`` returned.
    """
    width = min(k + 1, ntotal)
    distances, indices = raw_search(queries, width)
    n_rows = distances.shape[0]
    if width > k:
        kth = distances[:, k - 1]
        boundary = (distances[:, k] == kth) & torch.isfinite(kth)
        first_distances, first_indices = distances, indices
        distances, indices = distances[:, :k].clone(), indices[:, :k].clone()
    else:
        boundary = torch.zeros(n_rows, dtype=torch.bool, device=distances.device)

    # Equal-distance runs inside rows that need no more candidates: reorder only those rows, so
    # continuous data pays one comparison per entry.
    runs = ((distances[:, 1:] == distances[:, :-1]) & torch.isfinite(distances[:, 1:])).any(dim=1)
    rows = (runs & ~boundary).nonzero().squeeze(1)
    if rows.numel():
        distances[rows], indices[rows] = order_rows(distances[rows], indices[rows], tie_break, generator)

    rows = boundary.nonzero().squeeze(1)
    if rows.numel():
        for chunk_rows, owner, candidate_distances, candidate_indices in _tied_candidates(
            raw_search, queries, rows, first_distances[rows], first_indices[rows], k, ntotal, max_bytes
        ):
            distances[chunk_rows], indices[chunk_rows] = _select_at_boundary(
                candidate_distances, candidate_indices, owner, k, tie_break, generator
            )

    if distances.shape[1] < k:
        pad = k - distances.shape[1]
        distances = torch.cat([distances, distances.new_full((n_rows, pad), float("inf"))], dim=1)
        indices = torch.cat([indices, indices.new_full((n_rows, pad), -1)], dim=1)
    return distances, indices


def _select_at_boundary(
    distances: Tensor, indices: Tensor, owner: Tensor, k: int, tie_break: str, generator: torch.Generator
) -> tuple[Tensor, Tensor]:
    """Final (R, k) rows from candidate lists shared by several rows.

    Args:
        distances: (U, L) ascending candidates of U distinct queries, holding every entry at a
            distance <= the k-th (the k-th distance ties with the (k+1)-th).
        indices: (U, L) their indices.
        owner: (R,) the candidate list of each row.

    Returns:
        (distances (R, k), indices (R, k)): every entry nearer than the k-th distance, then a
        uniform random subset (``"random"``, independent per row) or the lowest indices
        (``"index"``) of the entries tying with it, ordered by (distance, tie key).
    """
    if tie_break == "index":
        distances, indices = order_rows(distances, indices, tie_break, generator)
        return distances[owner, :k], indices[owner, :k]
    kth = distances[:, k - 1 : k]
    n_nearer = (distances < kth).sum(dim=1)[owner]
    n_tied = (distances == kth).sum(dim=1)[owner]
    positions = _positions_with_random_ties(n_nearer, n_tied, k, generator)
    rows = owner[:, None]
    return order_rows(distances[rows, positions], indices[rows, positions], tie_break, generator)


def _positions_with_random_ties(n_nearer: Tensor, n_tied: Tensor, k: int, generator: torch.Generator) -> Tensor:
    """Positions (R, k) in ascending candidate lists: the ``n_nearer`` first ones, then
    ``k - n_nearer`` drawn uniformly without replacement from the ``n_tied`` that follow.

    Floyd's algorithm, vectorised over rows: O(R k^2) whatever the number of tied entries (all
    the zero situations of a large memory tie with a "nothing sensed" query).
    """
    n_rows, device = n_nearer.shape[0], n_nearer.device
    n_chosen = k - n_nearer
    uniforms = torch.rand((n_rows, k), generator=generator, device=generator.device, dtype=torch.float64).to(device)
    # Step j of Floyd draws r in [0, j] and takes j instead if r was already drawn (j is new by
    # construction). Columns past a row's k - n_nearer draws are computed and never used.
    last = (n_tied - n_chosen)[:, None] + torch.arange(k, device=device)
    draws = torch.minimum((uniforms * (last + 1).to(torch.float64)).long(), last)
    chosen = draws.clone()
    for slot in range(1, k):
        taken = (chosen[:, :slot] == draws[:, slot : slot + 1]).any(dim=1)
        chosen[:, slot] = torch.where(taken, last[:, slot], draws[:, slot])
    slots = torch.arange(k, device=device).expand(n_rows, k)
    tied_slot = (slots - n_nearer[:, None]).clamp(min=0)
    return torch.where(slots < n_nearer[:, None], slots, n_nearer[:, None] + chosen.gather(1, tied_slot))


def _unique_rows(rows: Tensor) -> tuple[Tensor, Tensor]:
    """``torch.unique(rows, dim=0, return_inverse=True)``; on CPU by the compiled kernel when it
    builds (same result: torch's CPU ``unique_dim`` compares rows one tensor op at a time)."""
    if rows.device.type == "cpu" and rows.dtype == torch.float32:
        from lazyq_torch.matchers import kernels

        if kernels.available():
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
        # Grow fast: a re-search of the few distinct tied queries is cheap even with a large k.
        width = min(max(4 * width, _MIN_RESEARCH_WIDTH), ntotal)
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
