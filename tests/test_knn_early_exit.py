"""The early exit of the exact kNN scans (``knn.c``'s ``topk_scan``) and the order of their rows.

A row of the top-w scan is final once its w-th distance is exactly 0 (no distance is below +0 and
an equal one comes later in index order): a group of queries whose rows are all final stops
scanning, and ``lq_l1_topk_cols`` groups the rows by their nonzero components so that the zero
queries of a memory (every "nothing sensed" situation is the zero vector) fill such groups. The
rows that finish also include the min filter's fallbacks (their exact scan starts from the bound of
their kept keys). Each test here compares with :func:`kernels.reference_l1_topk` on data made for
the exit: many all-zero keys and queries (some with -0.0 components), keys at tiny positive
distances from the zero queries *before* most zero keys in index order (an exit below some epsilon
instead of at 0 would keep them), a repeated key with negative components (nonzero queries at
distance 0 from more than w keys), and group sizes that mix finished and unfinished rows; on sparse
keys (the block-column scan), dense keys (the min filter and the plain exact scan), wide rows
(D > 64), thread splits by rows and by keys, and the small-call path (``lq_search_ties``).
tests/test_portability.py runs the same kinds of searches on every SIMD build.
"""

from __future__ import annotations

import pytest
import torch

from lazyq_torch import native
from lazyq_torch.matchers import kernel_ties, kernels

pytestmark = pytest.mark.skipif(not kernels.available(), reason=f"no compiled kernels: {native.failure()}")

N_KEYS = 1500
N_TINY = 80
"""Keys at tiny positive distances from the zero queries, first in index order: more than the min
filter keeps per row (64), so that its zero rows fall back to the exact scan with a positive bound."""
N_QUERIES = 45
"""Queries per search, not a multiple of 8: 15 zero rows (the scan's groups of 8 by nonzero
components: one of zero rows, then 7 beside a row that does not finish)."""


def zero_heavy(dim: int, dense: bool, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(keys, queries) as described in the module docstring; ``dense``: the other keys are
    dense (the filter's path), else one or two nonzero components each (block columns)."""
    g = torch.Generator().manual_seed(seed)
    if dense:
        keys = torch.rand((N_KEYS, dim), generator=g) * 2 - 1
    else:
        keys = torch.zeros((N_KEYS, dim))
        rows = torch.arange(N_KEYS)
        keys[rows, torch.randint(0, dim, (N_KEYS,), generator=g)] = torch.rand(N_KEYS, generator=g) * 2 - 1
        second = rows[torch.rand(N_KEYS, generator=g) < 0.3]
        keys[second, torch.randint(0, dim, (second.numel(),), generator=g)] = -torch.rand(second.numel(), generator=g)
    zero = torch.rand(N_KEYS, generator=g) < 0.4
    zero[:N_TINY] = False  # the tiny keys below come first
    keys[zero] = 0.0
    negative_zero = zero & (torch.rand(N_KEYS, generator=g) < 0.5)
    keys[negative_zero, : dim // 2] = -0.0
    tiny = torch.zeros((N_TINY, dim))
    values = torch.tensor([1e-7, -1e-30, 1e-41, -2e-45]).repeat(N_TINY // 4)
    tiny[torch.arange(N_TINY), torch.randint(0, dim, (N_TINY,), generator=g)] = values
    keys[:N_TINY] = tiny
    repeated = torch.rand(dim, generator=g) * 2 - 1
    repeated[::3] = -repeated[::3].abs()
    keys[torch.randperm(N_KEYS - N_TINY, generator=g)[:20] + N_TINY] = repeated  # 20 copies, past the tiny keys
    queries = torch.rand((N_QUERIES, dim), generator=g) * 2 - 1
    if not dense:
        queries[torch.rand((N_QUERIES, dim), generator=g) < 0.9] = 0.0
    queries[torch.arange(N_QUERIES), torch.randint(0, dim, (N_QUERIES,), generator=g)] = 0.5  # none zero
    queries[:15] = 0.0
    queries[:4, :3] = -0.0
    queries[15:20] = repeated
    queries[20:24] = tiny[:4]
    queries[24:27] = keys[100:103] + 0.25
    order = torch.randperm(N_QUERIES, generator=g)
    return keys.contiguous(), queries[order].contiguous()


def check(queries: torch.Tensor, keys: torch.Tensor, widths, n_threads: int) -> None:
    """Every width's search (the block columns found, given or none) against the reference."""
    packed = kernels.pack(keys)
    reference = kernels.reference_l1_topk(queries, keys, max(widths))
    for width in widths:
        for columns in (kernels.FIND_COLUMNS, kernels.sparse_columns(packed), None):
            got = kernels.l1_topk(queries, packed, keys.shape[0], width, n_threads=n_threads, columns=columns)
            bad = (got[0] != reference[0][:, :width]).any(1) | (got[1] != reference[1][:, :width]).any(1)
            assert not bad.any(), (
                f"width {width}: rows {bad.nonzero().flatten().tolist()[:10]} differ from the reference"
            )


def test_the_data_exercise_the_exit():
    for dense in (False, True):
        keys, queries = zero_heavy(32, dense, seed=0)
        assert (kernels.sparse_columns(kernels.pack(keys)) is None) == dense  # filter vs block columns
        distances = kernels.reference_l1_distances(queries, keys)
        at_zero = (distances == 0).sum(1)
        assert (queries == 0).all(1).sum() == 15 and (at_zero >= 17).sum() == 20  # and the repeated key's rows
        first_zero = (distances == 0).float().argmax(1)
        tiny = (distances > 0) & (distances < 1e-6)
        assert ((tiny[:, :N_TINY].sum(1) >= 16) & (first_zero >= N_TINY)).sum() == 15  # an epsilon exit would differ


@pytest.mark.parametrize("dense", [False, True], ids=["sparse", "dense"])
@pytest.mark.parametrize("n_threads", [1, 2])
def test_every_width_equals_the_reference(monkeypatch, dense, n_threads):
    monkeypatch.setattr(kernels, "_SMALL_WORK", 0)  # two threads split even these small searches
    keys, queries = zero_heavy(32, dense, seed=1)
    widths = [*range(1, 17), 40]
    check(queries, keys, widths, n_threads)
    check(queries[:12].contiguous(), keys, widths, n_threads)  # 12 < 16 rows: no filter; 2 threads split keys


@pytest.mark.parametrize("dim", [7, 70])
def test_narrow_and_wide_rows(dim):
    for dense in (False, True):
        keys, queries = zero_heavy(dim, dense, seed=dim)
        check(queries, keys, (1, 10, 16, 40), 1)


@pytest.mark.parametrize("dense", [False, True], ids=["sparse", "dense"])
def test_the_small_call_path(dense):
    keys, queries = zero_heavy(32, dense, seed=2)
    packed = kernels.pack(keys)
    for k in (1, 9, kernel_ties.SMALL_SEARCH_WIDTH):
        expected = kernels.reference_l1_topk(queries, keys, k)
        for columns in (kernels.sparse_columns(packed), None):
            got = kernel_ties.search_ties(queries, packed, N_KEYS, k, columns, "index", None)
            assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])
