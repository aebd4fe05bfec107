"""Exact L1 k-NN kernels on CPU (bindings of ``csrc/knn.c``) and their torch references.

Packing, canonical (distance, index) order, search strategies and the min filter: docs/design.md §8.
Every function here needs :func:`available`; callers test it and use torch otherwise.
"""

from __future__ import annotations

import weakref
from pathlib import Path
from typing import Optional, Union

import torch
from torch import Tensor

from lazyq_torch import native

CSRC = Path(__file__).resolve().parent / "csrc"
"""The C files of the matchers' kernels (``knn.c``, ``ivf.c``) and their header ``knn.h``."""

LANES = 16
"""Keys per packed block (the 16 lanes of the kernels' vector type, ``lazyq_simd.h``)."""

HEAP_MAX_WIDTH = 4096
"""Largest width searched with per-query heaps; wider searches sort dense distance blocks."""

SORTED_LIST_WIDTH = 16
"""Widths up to this keep a sorted vector per query (branch-free insertion) instead of a heap."""

_SMALL_WORK = 1 << 22
"""Below this many query-key-component triples a call runs on one thread (docs/design.md §8)."""

SIGNATURES = {
    "lq_l1_topk": "p i i p i i i i p p",
    "lq_l1_dense": "p i i p i p",
    "lq_l1_select": "p i i p i i p p",
    "lq_unique_rows": "p i i p p",
    "lq_unique_rows_sorted": "p i i p p",
    "lq_block_columns": "p i i p",
    "lq_l1_topk_cols": "p i i p i i i i p p p",
    "lq_sparse_columns": "p i i i p",
    "lq_tie_flags": "p i i i p",
    "lq_select_ties": "p i i i i u u p p p",
    "lq_search_ties": "p i i p i p i i u u p p p",
    "lq_select_ties_few": "p i i i i p p p p",
}
"""The functions of ``knn.c`` and their argument codes (:func:`lazyq_torch.native.declare`), also
linked into the lazy-Q decision's library."""

_LIBRARY = native.Library(
    "lazyq_knn",
    [CSRC / "knn.c"],
    signatures=SIGNATURES,
    include_dirs=[CSRC],
    fallback="compiled kernels unavailable, using torch fallbacks",
)

# The k-NN library (built on first use; None / False where disabled or unbuildable, the failure
# reported once as a RuntimeWarning), why it failed, and its SIMD path (one of SIMD_PATHS).
library = _LIBRARY.get
available = _LIBRARY.available
failure = _LIBRARY.failure
simd_path = _LIBRARY.simd_path

SIMD_PATHS = ("avx2", "vector", "scalar")
"""The SIMD paths of the C kernels, best first (docs/design.md §8); each gives the same results bit for bit."""


def _call(name: str, *args) -> int:
    """``knn.c``'s ``name`` on ``args`` (tensors passed as pointers); ``MemoryError`` where it returns -1."""
    result = getattr(library(), name)(*[native.pointer(a) if isinstance(a, Tensor) else a for a in args])
    native.check(min(result, 0), name)
    return result


def _over_rows(name: str, queries: Tensor, args: tuple, outs: tuple[Tensor, ...], parts: int) -> None:
    """``name(queries, B, D, *args, *outs)`` over ``parts`` slices of the query rows (and of ``outs``) in parallel."""

    def task(start: int, stop: int) -> None:
        _call(name, queries[start:stop], stop - start, queries.shape[1], *args, *(out[start:stop] for out in outs))

    native.run_parallel(task, queries.shape[0], parts)


def pack(keys: Tensor) -> Tensor:
    """Pack keys (N, D) float32 CPU into blocks of 16: (ceil(N / 16), D, 16), zero padded (lanes past N never returned)."""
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


def _padded(distances: Tensor, indices: Tensor, width: int) -> tuple[Tensor, Tensor]:
    """Rows (R, <= width) padded to ``width`` columns with ``+inf`` / ``-1``."""
    if distances.shape[1] < width:
        n_rows, pad = distances.shape[0], width - distances.shape[1]
        distances = torch.cat([distances, distances.new_full((n_rows, pad), float("inf"))], dim=1)
        indices = torch.cat([indices, indices.new_full((n_rows, pad), -1)], dim=1)
    return distances, indices


FIND_COLUMNS = "find"
"""``l1_topk(columns=FIND_COLUMNS)``: the kernel finds the block columns of the keys in each call."""


def sparse_columns(packed: Tensor) -> Optional[Tensor]:
    """The block columns of packed keys (int64 (n_blocks,): bit j set when component j is nonzero in
    some key of the block) when the keys are sparse enough for the scans to skip components (at
    most 3/4 of the block columns nonzero, D <= 64), else None (the dense scan). A constant of the
    keys, computed once and passed to every :func:`l1_topk` (``columns=``).
    """
    n_blocks, dim = packed.shape[0], packed.shape[1]
    columns = torch.empty(max(n_blocks, 1), dtype=torch.int64)
    return columns if _call("lq_sparse_columns", packed, dim, 0, n_blocks, columns) else None


def l1_topk(
    queries: Tensor,
    packed: Tensor,
    n_keys: int,
    width: int,
    *,
    n_threads: int | None = None,
    max_bytes: int = 256 * 2**20,
    columns: Union[Tensor, None, str] = FIND_COLUMNS,
) -> tuple[Tensor, Tensor]:
    """Exact top-``width`` L1 neighbours, rows ascending by (distance, index).

    Args:
        queries: (B, D) float32 (moved to CPU).
        packed: :func:`pack` of the N keys.
        n_keys: N.
        width: 1 <= width; columns past N are padded with ``+inf`` / ``-1``.
        n_threads: threads for large calls; None = ``torch.get_num_threads()``.
        max_bytes: budget of one dense distance block (widths above :data:`HEAP_MAX_WIDTH` or N / 4).
        columns: :func:`sparse_columns` of ``packed`` (or None: the dense scan); by default the
            kernel finds them in each call. The results are the same whichever is given.

    Returns:
        distances (B, width) float32 and indices (B, width) int64, on CPU.
    """
    dim = packed.shape[1]
    queries = _as_queries(queries, dim)
    n_queries = queries.shape[0]
    if width > HEAP_MAX_WIDTH or (width > SORTED_LIST_WIDTH and 4 * width > n_keys):  # a large share of the keys
        return _dense_topk(queries, packed, n_keys, width, n_threads=n_threads, max_bytes=max_bytes)
    distances = torch.empty((n_queries, width), dtype=torch.float32)
    indices = torch.empty((n_queries, width), dtype=torch.int64)
    if n_queries == 0:
        return distances, indices
    n_blocks = packed.shape[0]
    parts = _parts(n_queries * n_keys * dim, max(n_queries, n_blocks), n_threads)
    if parts > 1 and n_queries < 8 * parts:
        return _topk_split_keys(queries, packed, n_keys, width, parts)
    name, extra = ("lq_l1_topk", ()) if isinstance(columns, str) else ("lq_l1_topk_cols", (columns,))
    _over_rows(name, queries, (packed, n_keys, 0, n_blocks, width, *extra), (distances, indices), parts)
    return distances, indices


def _topk_split_keys(queries: Tensor, packed: Tensor, n_keys: int, width: int, parts: int) -> tuple[Tensor, Tensor]:
    """Few queries, many keys: each thread scans a range of key blocks, then the lists merge."""
    n_queries, dim = queries.shape
    distances = torch.empty((parts, n_queries, width), dtype=torch.float32)
    indices = torch.empty((parts, n_queries, width), dtype=torch.int64)
    bounds = [packed.shape[0] * part // parts for part in range(parts + 1)]

    def task(start: int, stop: int) -> None:
        for part in range(start, stop):
            lo, hi = bounds[part], bounds[part + 1]  # this part's key blocks
            _call("lq_l1_topk", queries, n_queries, dim, packed, n_keys, lo, hi, width, distances[part], indices[part])

    native.run_parallel(task, parts, parts)
    return merge_canonical(
        distances.transpose(0, 1).reshape(n_queries, -1), indices.transpose(0, 1).reshape(n_queries, -1), width
    )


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
    dim = packed.shape[1]
    queries = _as_queries(queries, dim)
    n_queries = queries.shape[0]
    out = torch.empty((n_queries, n_keys), dtype=torch.float32)
    if n_queries == 0 or n_keys == 0:
        return out
    _over_rows("lq_l1_dense", queries, (packed, n_keys), (out,), _parts(n_queries * n_keys * dim, n_queries, n_threads))
    return out


_MEMO_ENTRIES = 1 << 22
"""Largest number of (row, key) entries the dense path remembers between calls (48 MB)."""

_memo: tuple = ()  # (weakref to packed, n_keys, rows (U, D), distances (U, N), indices (U, N))


def _dense_topk(
    queries: Tensor, packed: Tensor, n_keys: int, width: int, *, n_threads: int | None, max_bytes: int
) -> tuple[Tensor, Tensor]:
    """Wide widths: dense distance rows fully sorted in C; the last call's sorted rows are
    remembered (for the same packed tensor) and reused by a later call for the same queries."""
    global _memo
    n_queries, dim = queries.shape
    if n_keys >= 2**31:
        raise ValueError("the wide selection kernel packs indices in 32 bits: N must be < 2**31")
    keep = min(width, n_keys)
    hits = torch.full((n_queries,), -1, dtype=torch.int64)
    memo = _memo
    if memo and memo[0]() is packed and memo[1] == n_keys:
        cached_rows = memo[2]
        _, inverse, first = unique_rows(torch.cat((cached_rows, queries)), return_first=True)
        found = first[inverse[cached_rows.shape[0] :]]  # the first equal row: a cached one if any
        hits = torch.where(found < cached_rows.shape[0], found, hits)
    missing = (hits < 0).nonzero().squeeze(1)
    full_d = torch.empty((missing.numel(), n_keys), dtype=torch.float32)
    full_i = torch.empty((missing.numel(), n_keys), dtype=torch.int64)
    if missing.numel():
        rows = queries.index_select(0, missing)
        parts = _parts(rows.shape[0] * n_keys * dim, rows.shape[0], n_threads)
        _over_rows("lq_l1_select", rows, (packed, n_keys, n_keys), (full_d, full_i), parts)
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
    if missing.numel() and missing.numel() * n_keys <= _MEMO_ENTRIES:
        _memo = (weakref.ref(packed), n_keys, queries.index_select(0, missing), full_d, full_i)
    return _padded(distances.contiguous(), indices.contiguous(), width)


def _unique(name: str, rows: Tensor) -> tuple[Tensor, Tensor]:
    """``name``'s inverse map (B,) of float32 CPU contiguous ``rows`` into its distinct rows, and their first rows."""
    inverse = torch.empty(rows.shape[0], dtype=torch.int64)
    first = torch.empty(rows.shape[0], dtype=torch.int64)
    if rows.shape[0]:
        first = first[: _call(name, rows, rows.shape[0], rows.shape[1], inverse, first)]
    return inverse, first


def unique_rows(rows: Tensor, return_first: bool = False):
    """The distinct rows (bit for bit) of float32 rows (B, D) in order of first occurrence: unique
    (U, D) and inverse (B,) int64 with ``unique[inverse] == rows`` (and, ``return_first``, first (U,):
    the row number of each one's first occurrence)."""
    rows = rows.detach().to("cpu", torch.float32).contiguous()
    inverse, first = _unique("lq_unique_rows", rows)
    distinct = rows.index_select(0, first)
    return (distinct, inverse, first) if return_first else (distinct, inverse)


def unique_rows_sorted(rows: Tensor) -> tuple[Tensor, Tensor]:
    """Exactly ``torch.unique(rows, dim=0, return_inverse=True)`` for float32 CPU rows, fast: the
    distinct rows sorted lexicographically by value (``-0 == +0``), and the inverse map (B,)."""
    rows = rows.detach().contiguous()
    inverse, first = _unique("lq_unique_rows_sorted", rows)
    return rows.index_select(0, first), inverse


# ---------------------------------------------------------------------- torch references


def reference_l1_distances(queries: Tensor, keys: Tensor) -> Tensor:
    """(B, N) float32 L1 distances summed in the kernels' order (docs/design.md §8), with torch ops
    on any device: the specification the kernels are tested against bit for bit."""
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
    "FIND_COLUMNS",
    "sparse_columns",
    "HEAP_MAX_WIDTH",
    "LANES",
    "available",
    "failure",
    "simd_path",
    "l1_distances",
    "l1_topk",
    "library",
    "merge_canonical",
    "pack",
    "reference_l1_distances",
    "reference_l1_topk",
    "unique_rows",
    "unique_rows_sorted",
]
