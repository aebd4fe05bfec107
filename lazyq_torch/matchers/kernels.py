"""Fast exact L1 kernels on CPU and their torch references (DESIGN §4, §8).

The compiled kernels (:mod:`lazyq_torch.matchers.native`) compute every L1 distance as the sequential
float32 sum ``acc = 0; for j in 0..D-1: acc = acc + |q_j - k_j|``, for every key alike, so
bit-equal keys give bit-equal distances (the tie-breaking of :mod:`~lazyq_torch.matchers.ties`
compares distances exactly). :func:`reference_l1_distances` computes the same sums with torch
ops in the same order; the fast paths are tested equal to it bit for bit.

The top-width results are *canonical*: rows ascending by (distance, index), so among keys at
the boundary distance the lowest indices are returned. The tie-breaking's random draws then see
the same input whatever the thread split or the block size, and every fast path gives the same
results as :func:`reference_l1_topk`.

Keys are packed once in blocks of 16 (:func:`pack`, shape (ceil(N / 16), D, 16)) so one
AVX-512 register holds one component of 16 keys; a search keeps a max-heap of width entries
per query and never materialises the (B, N) distance matrix. Widths above
:data:`HEAP_MAX_WIDTH` (re-searches of huge tie sets) compute dense distance blocks of at most
``max_bytes`` and sort them.

Every function here needs :func:`lazyq_torch.matchers.native.available`; callers test it and use torch
otherwise.
"""

from __future__ import annotations

import weakref

import torch
from torch import Tensor

from lazyq_torch.matchers import native
from lazyq_torch.checks import all_finite

LANES = 16
"""Keys per packed block (one AVX-512 register of float32)."""

HEAP_MAX_WIDTH = 4096
"""Largest width searched with per-query heaps; wider searches sort dense distance blocks."""

SORTED_LIST_WIDTH = 16
"""Widths up to this keep a sorted vector per query (branch-free insertion) instead of a heap."""

_SMALL_WORK = 1 << 22
"""Below this many query-key-component triples a call runs on one thread (DESIGN §8: tiny calls
stall with two threads when another process holds a core)."""


def available() -> bool:
    """Whether the compiled kernels can be used in this process."""
    return native.available()


def pack(keys: Tensor) -> Tensor:
    """Pack keys (N, D) float32 CPU into blocks of 16: (ceil(N / 16), D, 16), zero padded.

    Padded lanes are never returned (the kernels mask lanes past N).
    """
    n_keys, dim = keys.shape
    n_blocks = -(-n_keys // LANES)
    padded = keys.new_zeros((n_blocks * LANES, dim), dtype=torch.float32)
    padded[:n_keys] = keys
    return padded.view(n_blocks, LANES, dim).transpose(1, 2).contiguous()


def _as_queries(queries: Tensor, dim: int) -> Tensor:
    if queries.ndim != 2 or queries.shape[1] != dim:
        raise ValueError(f"queries must have shape (B, {dim}), got {tuple(queries.shape)}")
    return queries.detach().to("cpu", torch.float32).contiguous()


def _parts(work: int, n_items: int, n_threads: int | None) -> int:
    threads = native.n_threads() if n_threads is None else max(1, int(n_threads))
    return 1 if work < _SMALL_WORK else min(threads, n_items)


def l1_topk(
    queries: Tensor, packed: Tensor, n_keys: int, width: int, *, n_threads: int | None = None,
    max_bytes: int = 256 * 2**20,
) -> tuple[Tensor, Tensor]:
    """Exact top-``width`` L1 neighbours, rows ascending by (distance, index).

    Args:
        queries: (B, D) float32 (moved to CPU).
        packed: :func:`pack` of the N keys.
        n_keys: N.
        width: 1 <= width; columns past N are padded with ``+inf`` / ``-1``.
        n_threads: threads for large calls; None = ``torch.get_num_threads()``.
        max_bytes: budget of one dense distance block (only for widths above
            :data:`HEAP_MAX_WIDTH` or above N / 4, which sort dense rows).

    Returns:
        distances (B, width) float32 and indices (B, width) int64, on CPU.
    """
    lib = native.library()
    dim = packed.shape[1]
    queries = _as_queries(queries, dim)
    n_queries = queries.shape[0]
    if width > HEAP_MAX_WIDTH or (width > SORTED_LIST_WIDTH and 4 * width > n_keys):
        # A large share of the keys (re-searches of big tie sets): sorting dense rows is cheaper.
        return _dense_topk(queries, packed, n_keys, width, n_threads=n_threads, max_bytes=max_bytes)
    distances = torch.empty((n_queries, width), dtype=torch.float32)
    indices = torch.empty((n_queries, width), dtype=torch.int64)
    if n_queries == 0:
        return distances, indices
    n_blocks = packed.shape[0]
    parts = _parts(n_queries * n_keys * dim, max(n_queries, n_blocks), n_threads)
    if parts > 1 and n_queries < 8 * parts:
        return _topk_split_keys(lib, queries, packed, n_keys, width, parts)

    def task(start: int, stop: int) -> None:
        native.check(lib.lq_l1_topk(native.pointer(queries[start:stop]), stop - start, dim, native.pointer(packed),
                                    n_keys, 0, n_blocks, width, native.pointer(distances[start:stop]),
                                    native.pointer(indices[start:stop])), "lq_l1_topk")

    native.run_parallel(task, n_queries, parts)
    return distances, indices


def _topk_split_keys(lib, queries: Tensor, packed: Tensor, n_keys: int, width: int,
                     parts: int) -> tuple[Tensor, Tensor]:
    """Few queries, many keys: each thread scans a range of key blocks, then the lists merge."""
    n_queries, dim = queries.shape
    n_blocks = packed.shape[0]
    distances = torch.empty((parts, n_queries, width), dtype=torch.float32)
    indices = torch.empty((parts, n_queries, width), dtype=torch.int64)
    bounds = [n_blocks * part // parts for part in range(parts + 1)]

    def task(start: int, stop: int) -> None:
        for part in range(start, stop):
            native.check(lib.lq_l1_topk(native.pointer(queries), n_queries, dim, native.pointer(packed), n_keys,
                                        bounds[part], bounds[part + 1], width, native.pointer(distances[part]),
                                        native.pointer(indices[part])), "lq_l1_topk")

    native.run_parallel(task, parts, parts)
    return merge_canonical(distances.transpose(0, 1).reshape(n_queries, -1),
                           indices.transpose(0, 1).reshape(n_queries, -1), width)


def merge_canonical(distances: Tensor, indices: Tensor, width: int) -> tuple[Tensor, Tensor]:
    """The first ``width`` entries by (distance, index) of rows of candidates (padding ``-1`` last)."""
    order_key = torch.where(indices < 0, torch.full_like(indices, torch.iinfo(torch.int64).max), indices)
    by_index = order_key.argsort(dim=1, stable=True)
    distances, indices = distances.gather(1, by_index), indices.gather(1, by_index)
    distances, by_distance = distances.sort(dim=1, stable=True)
    indices = indices.gather(1, by_distance)
    return distances[:, :width].contiguous(), indices[:, :width].contiguous()


def l1_distances(queries: Tensor, packed: Tensor, n_keys: int, *, n_threads: int | None = None) -> Tensor:
    """Every distance (B, N) float32, the kernel's summation order (= :func:`reference_l1_distances`)."""
    lib = native.library()
    dim = packed.shape[1]
    queries = _as_queries(queries, dim)
    n_queries = queries.shape[0]
    out = torch.empty((n_queries, n_keys), dtype=torch.float32)
    if n_queries == 0 or n_keys == 0:
        return out

    def task(start: int, stop: int) -> None:
        native.check(lib.lq_l1_dense(native.pointer(queries[start:stop]), stop - start, dim, native.pointer(packed),
                                     n_keys, native.pointer(out[start:stop])), "lq_l1_dense")

    native.run_parallel(task, n_queries, _parts(n_queries * n_keys * dim, n_queries, n_threads))
    return out


_MEMO_ENTRIES = 1 << 22
"""Largest number of (row, key) entries the dense path remembers between calls (48 MB)."""

_memo: tuple = ()  # (weakref to packed, n_keys, rows (U, D), distances (U, N), indices (U, N))


def _dense_topk(queries: Tensor, packed: Tensor, n_keys: int, width: int, *, n_threads: int | None,
                max_bytes: int) -> tuple[Tensor, Tensor]:
    """Wide widths: dense distance rows (8 at a time per thread) fully sorted in C.

    The re-searches of a tie set come in rounds of growing width over the same queries (see
    :mod:`~lazyq_torch.matchers.ties`); each row is sorted completely anyway, so the last call's
    sorted rows are remembered (for the same packed keys, up to :data:`_MEMO_ENTRIES`) and a
    later call takes its prefix instead of searching again. A pure memo: results are unchanged.
    """
    global _memo
    lib = native.library()
    n_queries, dim = queries.shape
    if n_keys >= 2**31:
        raise ValueError("the wide selection kernel packs indices in 32 bits: N must be < 2**31")
    keep = min(width, n_keys)
    hits = torch.full((n_queries,), -1, dtype=torch.int64)
    memo = _memo
    if memo and memo[0]() is packed and memo[1] == n_keys:
        cached_rows = memo[2]
        _, inverse, first = unique_rows(torch.cat((cached_rows, queries)), return_first=True)
        found = first[inverse[cached_rows.shape[0]:]]  # the first equal row: a cached one if any
        hits = torch.where(found < cached_rows.shape[0], found, hits)
    missing = (hits < 0).nonzero().squeeze(1)
    full_d = torch.empty((missing.numel(), n_keys), dtype=torch.float32)
    full_i = torch.empty((missing.numel(), n_keys), dtype=torch.int64)
    if missing.numel():
        rows = queries.index_select(0, missing)

        def task(start: int, stop: int) -> None:
            native.check(lib.lq_l1_select(native.pointer(rows[start:stop]), stop - start, dim, native.pointer(packed),
                                          n_keys, n_keys, native.pointer(full_d[start:stop]),
                                          native.pointer(full_i[start:stop])), "lq_l1_select")

        native.run_parallel(task, rows.shape[0], _parts(rows.shape[0] * n_keys * dim, rows.shape[0], n_threads))
    if missing.numel() == n_queries:
        distances, indices = full_d[:, :keep], full_i[:, :keep]
    elif not missing.numel():
        distances = memo[3].index_select(0, hits)[:, :keep]
        indices = memo[4].index_select(0, hits)[:, :keep]
    else:
        distances = torch.empty((n_queries, keep), dtype=torch.float32)
        indices = torch.empty((n_queries, keep), dtype=torch.int64)
        distances[missing], indices[missing] = full_d[:, :keep], full_i[:, :keep]
        found_rows = (hits >= 0).nonzero().squeeze(1)
        distances[found_rows] = memo[3].index_select(0, hits[found_rows])[:, :keep]
        indices[found_rows] = memo[4].index_select(0, hits[found_rows])[:, :keep]
    if keep < width:  # only when width > N: pad
        distances = torch.cat((distances, distances.new_full((n_queries, width - keep), float("inf"))), dim=1)
        indices = torch.cat((indices, indices.new_full((n_queries, width - keep), -1)), dim=1)
    else:
        distances, indices = distances.contiguous(), indices.contiguous()
    if missing.numel() and missing.numel() * n_keys <= _MEMO_ENTRIES:
        _memo = (weakref.ref(packed), n_keys, queries.index_select(0, missing), full_d, full_i)
    return distances, indices


AGGREGATIONS = {"min": 1, "mean": 2, "max": 3}
"""The aggregations :class:`LazyKernel` computes in the kernel (codes of ``lq_lazy_sets``)."""


class LazyKernel:
    """A frozen memory prepared for the one-call lazy-Q decision (``lq_lazy_sets``), checked once.

    Args:
        situations: (N, D) memory situations.
        weighted_actions: (N, 2) the memory's weighted actions y.
        utilities: optional (N,) utilities, for the aggregation in the kernel.
        neighbours: optional (N, k) int64, for each entry e some k entries near its own key
            ``[s_e, y_e]`` (e.g. its k nearest, :func:`l1_topk` of the keys): their distances to a
            query key ``[s, y_e]`` bound that key's k-th distance, so the similar-set scans
            admit only entries below the bound. Any k distinct entries give exact results;
            near ones make the scans cheap. ``-1`` anywhere in a row: no bound for it.
    """

    def __init__(self, situations: Tensor, weighted_actions: Tensor, utilities: Tensor | None = None,
                 neighbours: Tensor | None = None) -> None:
        situations = situations.detach().to("cpu", torch.float32).contiguous()
        self.n_keys, self.dim = situations.shape
        self.packed = pack(situations)
        # per block of 16, the components some of its keys use (the situation distances skip the rest)
        self.block_columns = None
        lib = native.library()
        if lib is not None and self.dim <= 64:
            self.block_columns = torch.empty(self.packed.shape[0], dtype=torch.int64)
            native.check(lib.lq_block_columns(self.packed.data_ptr(), self.dim, self.packed.shape[0],
                                                           self.block_columns.data_ptr()), "lq_block_columns")
        self.actions = weighted_actions.detach().to("cpu", torch.float32).contiguous()
        if tuple(self.actions.shape) != (self.n_keys, 2):
            raise ValueError(f"weighted_actions must have shape (N, 2) = {(self.n_keys, 2)}")
        self.columns = self.actions.t().contiguous()
        self.utilities = None
        if utilities is not None:
            self.utilities = utilities.detach().to("cpu", torch.float32).contiguous()
            if tuple(self.utilities.shape) != (self.n_keys,):
                raise ValueError(f"utilities must have shape (N,) = ({self.n_keys},)")
            if not all_finite(self.utilities):
                raise ValueError("utilities must be finite (got NaN or inf)")
        self.neighbours = None
        if neighbours is not None:
            neighbours = neighbours.detach().to("cpu", torch.int64).contiguous()
            if neighbours.ndim != 2 or neighbours.shape[0] != self.n_keys:
                raise ValueError(f"neighbours must have shape (N, k) with N = {self.n_keys}, got {tuple(neighbours.shape)}")
            if self.n_keys and not bool(((neighbours >= -1) & (neighbours < self.n_keys)).all()):
                raise ValueError("neighbours must hold entry indices in [0, N) or -1")
            self.neighbours = neighbours

    def search(self, queries: Tensor, n_candidates: int, set_size: int, *, candidate_rule: tuple[str, tuple[int, int]],
               key_rule: tuple[str, tuple[int, int]], aggregation: str | None = None,
               n_threads: int | None = None) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
        """Both searches of a lazy-Q decision in one call, ties broken as the matchers break them.

        Candidates: the K nearest entries of each situation; similar sets: for each (robot,
        candidate c) the k nearest entries to the key ``[s, y_max(c, 0)]`` in the key space
        ``[s_i, y_i]``. Each search breaks its ties as
        :func:`lazyq_torch.matchers.ties.search_with_ties` does with its rule and seeds (key rows
        numbered ``b K + c``), over the kernel's distances: equal bit for bit to a
        :func:`l1_topk`-backed matcher searching the situations, then the keys.

        Args:
            queries: (B, D) situations s.
            n_candidates: K >= 1; set_size: k >= 1 (both <= :data:`HEAP_MAX_WIDTH` - 1; the
                neighbours, if any, must have k columns).
            candidate_rule, key_rule: ``(tie_break, seeds)`` of each search (seeds of
                :func:`~lazyq_torch.matchers.ties.draw_tie_seeds`; ignored for ``"index"``).
            aggregation: ``"min"``, ``"mean"`` or ``"max"`` to also compute the bounds and the
                comparator's choice in the kernel (needs the utilities), as
                :class:`~lazyq_torch.aggregators.Aggregator` and ``LazyQPolicy`` do.

        Returns:
            candidates (B, K) and similar (B, K, k) int64 entry indices, padded with -1; with an
            aggregation, the bounds (B, K) float32 (``-inf`` for padding) and best (B,) int64,
            the first candidate of the greatest bound; else None, None.
        """
        lib = native.library()
        queries = _as_queries(queries, self.dim)
        n_queries, n_keys = queries.shape[0], self.n_keys
        K, k, code = self._check_call(n_candidates, set_size, aggregation)
        candidates = torch.empty((n_queries, K), dtype=torch.int64)
        similar = torch.empty((n_queries, K, k), dtype=torch.int64)
        bounds = torch.empty((n_queries, K), dtype=torch.float32) if code else None
        best = torch.empty(n_queries, dtype=torch.int64) if code else None
        if n_queries == 0:
            return candidates, similar, bounds, best
        (c_rule, (ca, cb)), (s_rule, (sa, sb)) = candidate_rule, key_rule
        neighbours = None if self.neighbours is None else native.pointer(self.neighbours)
        utilities = None if self.utilities is None else native.pointer(self.utilities)
        block_columns = None if self.block_columns is None else self.block_columns.data_ptr()

        def task(start: int, stop: int) -> None:
            _check_lazy(lib.lq_lazy_sets(
                native.pointer(queries[start:stop]), stop - start, self.dim, native.pointer(self.packed),
                native.pointer(self.actions), native.pointer(self.columns), neighbours, n_keys, K, k,
                int(c_rule == "random"), ca, cb, int(s_rule == "random"), sa, sb, start,
                native.pointer(candidates[start:]), native.pointer(similar[start:]), utilities, code,
                native.pointer(bounds[start:]) if code else None, native.pointer(best[start:]) if code else None,
                None, None, block_columns))

        native.run_parallel(task, n_queries, self.parts(n_queries, K, n_threads))
        return candidates, similar, bounds, best

    def _check_call(self, n_candidates: int, set_size: int, aggregation: str | None) -> tuple[int, int, int]:
        """K, k and the aggregation's code (0: none) of a call, or ``ValueError``."""
        K, k = int(n_candidates), int(set_size)
        if not (1 <= K < HEAP_MAX_WIDTH and 1 <= k < HEAP_MAX_WIDTH):
            raise ValueError(f"n_candidates and set_size must be in [1, {HEAP_MAX_WIDTH - 1}], got {K} and {k}")
        if self.neighbours is not None and self.neighbours.shape[1] != k:
            raise ValueError(f"the neighbours have {self.neighbours.shape[1]} columns, set_size is {k}")
        if aggregation is None:
            return K, k, 0
        if aggregation not in AGGREGATIONS or self.utilities is None:
            raise ValueError(f"aggregation must be one of {tuple(AGGREGATIONS)} with utilities, got {aggregation!r}")
        return K, k, AGGREGATIONS[aggregation]

    def parts(self, n_queries: int, n_candidates: int, n_threads: int | None = None) -> int:
        """How many threads :meth:`search` splits a batch of ``n_queries`` over (1: one call,
        what :meth:`choose` always makes)."""
        work = self.n_keys * n_queries * (self.dim + 4 * int(n_candidates))
        return _parts(work, max(int(n_queries), 1), n_threads)

    def choose(self, queries: Tensor, n_candidates: int, set_size: int, *, candidate_rule: tuple[str, tuple[int, int]],
               key_rule: tuple[str, tuple[int, int]], aggregation: str, action_table: Tensor) -> Tensor:
        """Only the decision of :meth:`search` with an aggregation: ``action_table[candidates[b,
        best[b]].clamp(min=0)]`` (B, 2), gathered in the call, in one thread, nothing else returned
        (the per-step path of ``LazyQPolicy.act``). With ``"min"``, a robot's candidates are
        taken nearest first and a candidate's similar set is searched only when its bound could
        beat the best bound so far: it cannot when fewer than k entries have a greater utility,
        or when an entry of utility <= the best (the candidate itself or one of its precomputed
        near keys) is strictly nearer than the k-th nearest entry of greater utility. Same
        choice as :meth:`search`, most scans skipped (rewards are mostly 0).

        Args:
            queries: (B, D) float32 CPU, contiguous (not copied: checked for finiteness in the call).
            action_table: (N, 2) float32 CPU contiguous, e.g. the memory's (unweighted) actions.
        """
        lib = native.library()
        n_queries = queries.shape[0]
        if aggregation is None:
            raise ValueError(f"aggregation must be one of {tuple(AGGREGATIONS)} with utilities, got None")
        K, k, code = self._check_call(n_candidates, set_size, aggregation)
        if not (queries.dtype == torch.float32 and queries.device.type == "cpu" and queries.is_contiguous()
                and queries.ndim == 2 and queries.shape[1] == self.dim):
            raise ValueError(f"queries must be a contiguous float32 CPU tensor of shape (B, {self.dim})")
        if not (action_table.dtype == torch.float32 and action_table.is_contiguous()
                and tuple(action_table.shape) == (self.n_keys, 2)):
            raise ValueError(f"action_table must be a contiguous float32 tensor of shape ({self.n_keys}, 2)")
        chosen = torch.empty((n_queries, 2), dtype=torch.float32)
        if n_queries == 0:
            return chosen
        (c_rule, (ca, cb)), (s_rule, (sa, sb)) = candidate_rule, key_rule
        _check_lazy(lib.lq_lazy_sets(
            queries.data_ptr(), n_queries, self.dim, self.packed.data_ptr(), self.actions.data_ptr(),
            self.columns.data_ptr(), None if self.neighbours is None else self.neighbours.data_ptr(), self.n_keys, K, k,
            int(c_rule == "random"), ca, cb, int(s_rule == "random"), sa, sb, 0, None, None,
            self.utilities.data_ptr(), code, None, None, action_table.data_ptr(),
            chosen.data_ptr(), None if self.block_columns is None else self.block_columns.data_ptr()))
        return chosen


def _check_lazy(status: int) -> None:
    if status == -2:
        raise ValueError("queries must be finite (got NaN or inf)")
    native.check(status, "lq_lazy_sets")


def lazy_sets(
    queries: Tensor, situations: Tensor, weighted_actions: Tensor, n_candidates: int, set_size: int, *,
    candidate_rule: tuple[str, tuple[int, int]], key_rule: tuple[str, tuple[int, int]],
    neighbours: Tensor | None = None, n_threads: int | None = None,
) -> tuple[Tensor, Tensor]:
    """:meth:`LazyKernel.search` of a memory prepared for this one call: (candidates, similar)."""
    kernel = LazyKernel(situations, weighted_actions, neighbours=neighbours)
    candidates, similar, _, _ = kernel.search(queries, n_candidates, set_size, candidate_rule=candidate_rule,
                                              key_rule=key_rule, n_threads=n_threads)
    return candidates, similar


def unique_rows(rows: Tensor, return_first: bool = False):
    """Distinct rows (bit for bit) in order of first occurrence, and the inverse map.

    Args:
        rows: (B, D) float32.
        return_first: also return the first row of each distinct row.

    Returns:
        unique (U, D) and inverse (B,) int64 with ``unique[inverse] == rows`` (and first (U,)).
    """
    lib = native.library()
    rows = rows.detach().to("cpu", torch.float32).contiguous()
    inverse = torch.empty(rows.shape[0], dtype=torch.int64)
    first = torch.empty(rows.shape[0], dtype=torch.int64)
    if rows.shape[0] == 0:
        return (rows, inverse, first) if return_first else (rows, inverse)
    n_unique = lib.lq_unique_rows(native.pointer(rows), rows.shape[0], rows.shape[1], native.pointer(inverse),
                                  native.pointer(first))
    native.check(0 if n_unique >= 0 else -1, "lq_unique_rows")
    first = first[:n_unique]
    distinct = rows.index_select(0, first)
    return (distinct, inverse, first) if return_first else (distinct, inverse)


def unique_rows_sorted(rows: Tensor) -> tuple[Tensor, Tensor]:
    """Exactly ``torch.unique(rows, dim=0, return_inverse=True)`` for float32 CPU rows, fast.

    Distinct rows sorted lexicographically by value (``-0 == +0``), and the inverse map (B,).
    torch's CPU ``unique_dim`` compares rows with one tensor op each (tens of ms for 10k rows).
    """
    lib = native.library()
    rows = rows.detach().contiguous()
    inverse = torch.empty(rows.shape[0], dtype=torch.int64)
    first = torch.empty(rows.shape[0], dtype=torch.int64)
    if rows.shape[0] == 0:
        return rows.clone(), inverse
    n_unique = lib.lq_unique_rows_sorted(native.pointer(rows), rows.shape[0], rows.shape[1], native.pointer(inverse),
                                         native.pointer(first))
    native.check(0 if n_unique >= 0 else -1, "lq_unique_rows_sorted")
    return rows.index_select(0, first[:n_unique]), inverse


# ---------------------------------------------------------------------- torch references


def reference_l1_distances(queries: Tensor, keys: Tensor) -> Tensor:
    """(B, N) float32 L1 distances summed in the kernels' order, with torch ops (any device).

    ``acc = 0; for j in 0..D-1: acc = acc + |q_j - k_j|``: the specification the kernels are
    tested against bit for bit (``torch.cdist`` sums in another order).
    """
    queries = queries.to(torch.float32)
    keys = keys.to(torch.float32)
    acc = torch.zeros((queries.shape[0], keys.shape[0]), dtype=torch.float32, device=queries.device)
    for j in range(queries.shape[1]):
        acc = acc + (queries[:, j : j + 1] - keys[None, :, j]).abs()
    return acc


def reference_l1_topk(queries: Tensor, keys: Tensor, width: int) -> tuple[Tensor, Tensor]:
    """Canonical top-``width`` (ascending by (distance, index), padded ``+inf`` / ``-1``) by torch."""
    distances, indices = reference_l1_distances(queries, keys).sort(dim=1, stable=True)
    keep = min(width, keys.shape[0])
    out_d = torch.full((queries.shape[0], width), float("inf"), device=queries.device)
    out_i = torch.full((queries.shape[0], width), -1, dtype=torch.int64, device=queries.device)
    out_d[:, :keep], out_i[:, :keep] = distances[:, :keep], indices[:, :keep]
    return out_d, out_i


__all__ = [
    "AGGREGATIONS",
    "HEAP_MAX_WIDTH",
    "LazyKernel",
    "LANES",
    "available",
    "l1_distances",
    "l1_topk",
    "merge_canonical",
    "pack",
    "reference_l1_distances",
    "reference_l1_topk",
    "lazy_sets",
    "unique_rows",
    "unique_rows_sorted",
]
