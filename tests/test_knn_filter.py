"""The min filter of the exact kNN kernel (``lq_l1_topk``, every build, ``knn.c``): the
same results bit for bit as the fixed-order exact search, whatever the data.

Batched searches of 16 queries or more over dense keys rank every key by an approximate distance
(S(k) - 2 sum_j min(k_j, q_j)), keep the keys within a rigorous error margin of the running w-th,
and compute only those exactly. Each test here would fail if the margin were too small (the
adversarial near ties: keys whose approximate and exact distances order them differently), if the
fallbacks were wrong (rows whose kept keys overflow, non-finite or huge values), or if the scales
broke the bound (huge, tiny and subnormal magnitudes, negative values). The reference is
:func:`kernels.reference_l1_topk`; for non-finite data (where it has no meaning) a search of one
row at a time, which never takes the filter. Every build takes the filter (AVX2, SSE2 / NEON
vector extensions, scalar); the portability test runs these searches on each.
"""

from __future__ import annotations

import pytest
import torch

from lazyq_torch import native
from lazyq_torch.matchers import kernels

needs_kernels = pytest.mark.skipif(not kernels.available(), reason=f"no compiled kernels: {native.failure()}")

N_QUERIES = 40
"""Rows per batched search: enough for the filter (16), and not a multiple of its group of 5."""


def assert_same_as_reference(queries: torch.Tensor, keys: torch.Tensor, width: int) -> None:
    got = kernels.l1_topk(queries, kernels.pack(keys), keys.shape[0], width, n_threads=1)
    expected = kernels.reference_l1_topk(queries, keys, width)
    bad = ~((got[0] == expected[0]) | (got[0].isnan() & expected[0].isnan())).all(1) | (got[1] != expected[1]).any(1)
    assert not bad.any(), f"rows {bad.nonzero().flatten().tolist()[:10]} differ from the reference"
    assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])


def one_row_at_a_time(queries: torch.Tensor, packed: torch.Tensor, n_keys: int, width: int):
    """The exact scan, row by row (a call of one query never takes the filter)."""
    rows = [kernels.l1_topk(queries[i : i + 1], packed, n_keys, width, n_threads=1) for i in range(queries.shape[0])]
    return torch.cat([r[0] for r in rows]), torch.cat([r[1] for r in rows])


def near_ties(n_queries: int, dim: int, per_query: int, n_far: int, scale: float, seed: int, shift: float = 0.0):
    """Per query, ``per_query`` keys at the same real L1 distance from it up to the rounding of
    the keys (q + a signed permutation of one offset vector), among ``n_far`` far keys, shuffled:
    their exact float distances differ by a few ulps, their approximate ones by more and in
    another order, so the w nearest are decided by rounding. A ``shift`` of every component
    makes the sums of the approximate distances large beside the distances (their rounding
    errors then exceed the gaps between the near keys many times)."""
    generator = torch.Generator().manual_seed(seed)
    queries = (torch.rand((n_queries, dim), generator=generator) * 2 - 1) * scale + shift
    offset = torch.rand(dim, generator=generator) * (0.02 * scale)
    permuted = offset[torch.rand((n_queries * per_query, dim), generator=generator).argsort(dim=1)]
    signs = torch.randint(0, 2, (n_queries * per_query, dim), generator=generator).float() * 2 - 1
    near = queries.repeat_interleave(per_query, dim=0) + signs * permuted
    far = (torch.rand((n_far, dim), generator=generator) * 2 - 1) * (3 * scale) + 4 * scale + shift
    keys = torch.cat([near, far])
    return keys[torch.randperm(keys.shape[0], generator=generator)].contiguous(), queries


@needs_kernels
@pytest.mark.parametrize("width", [1, 10, 11, 16])
@pytest.mark.parametrize("scale", [1.0, 1e15, 1e-20])
def test_near_ties_decided_by_rounding(width, scale):
    keys, queries = near_ties(N_QUERIES, 32, per_query=30, n_far=1500, scale=scale, seed=width)
    exact = kernels.reference_l1_distances(queries, keys)
    kth = exact.sort(dim=1).values[:, width - 1 : width]
    assert ((exact - kth).abs() <= 8e-7 * kth).sum(1).min() >= width + 1  # the w-th is among near ties
    assert_same_as_reference(queries, keys, width)


@needs_kernels
@pytest.mark.parametrize("width", [1, 10, 16])
@pytest.mark.parametrize("shift", [1e3, -3e4])
def test_near_keys_far_from_the_origin(width, shift):
    keys, queries = near_ties(N_QUERIES, 32, per_query=30, n_far=1500, scale=1.0, seed=width, shift=shift)
    assert_same_as_reference(queries, keys, width)


@needs_kernels
@pytest.mark.parametrize("dim", [1, 7, 32, 33, 64, 65])
@pytest.mark.parametrize("width", [1, 10, 16, 17])
def test_uniform_and_signed_keys(dim, width):
    generator = torch.Generator().manual_seed(dim * 100 + width)
    keys = torch.rand((1203, dim), generator=generator) * 2 - 1
    queries = torch.rand((N_QUERIES, dim), generator=generator) * 2 - 1
    assert_same_as_reference(queries, keys, width)
    assert_same_as_reference(queries.abs(), keys.abs(), width)


@needs_kernels
@pytest.mark.parametrize("scale", [1e-44, 1e-40, 1e-30, 1e12, 1e28, 1e30, 1e36])
def test_huge_tiny_and_subnormal_scales(scale):
    """Scales where sums round differently (subnormals add exactly), and past the filter's limit
    (L1 > 2^100: the exact scan)."""
    generator = torch.Generator().manual_seed(7)
    keys = (torch.rand((800, 32), generator=generator) * scale).float()
    queries = (torch.rand((N_QUERIES, 32), generator=generator) * scale).float()
    assert_same_as_reference(queries, keys, 10)


@needs_kernels
def test_mixed_magnitudes():
    """One key of 1e10 widens every row's margin past its whole candidate list: each row falls
    back to the exact scan; the tiny keys tie with zero differences."""
    generator = torch.Generator().manual_seed(3)
    keys = torch.rand((900, 32), generator=generator)
    keys[17] = 1e10
    keys[100:200] *= 1e-12
    queries = torch.rand((N_QUERIES, 32), generator=generator) * 1e-6
    assert_same_as_reference(queries, keys, 11)


@needs_kernels
@pytest.mark.parametrize("copies", [5, 40, 200])
def test_duplicate_keys_and_overflowing_rows(copies):
    """Each query's nearest key repeated (equal exact distances, lowest indices first): up to a
    few dozen copies the filter keeps them all, more overflow its list and the row is searched
    exactly."""
    generator = torch.Generator().manual_seed(copies)
    queries = torch.rand((N_QUERIES, 32), generator=generator)
    nearest = queries + 0.01 * torch.rand((N_QUERIES, 32), generator=generator)
    keys = torch.cat([torch.rand((1000, 32), generator=generator) + 1, nearest.repeat(copies, 1)])
    keys = keys[torch.randperm(keys.shape[0], generator=generator)].contiguous()
    for width in (1, 10, 16):
        assert_same_as_reference(queries, keys, width)


@needs_kernels
def test_discrete_keys_with_heavy_ties():
    generator = torch.Generator().manual_seed(11)
    keys = torch.randint(0, 3, (2000, 32), generator=generator).float() / 2 - 0.5
    queries = torch.cat([keys[:10], torch.randint(0, 3, (N_QUERIES - 10, 32), generator=generator).float() / 2 - 0.5])
    for width in (1, 10, 16):
        assert_same_as_reference(queries, keys, width)


@needs_kernels
def test_signed_zeros():
    generator = torch.Generator().manual_seed(5)
    keys = torch.rand((700, 32), generator=generator) * (torch.rand((700, 32), generator=generator) < 0.5)
    keys = torch.where(torch.rand((700, 32), generator=generator) < 0.5, -keys, keys)  # -0.0 where zero
    queries = -keys[:N_QUERIES].clone()
    assert (keys == 0).any() and torch.signbit(keys[keys == 0]).any()
    assert_same_as_reference(queries, keys, 10)


@needs_kernels
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), 3e38])
@pytest.mark.parametrize("where", ["key", "query"])
def test_non_finite_values_take_the_exact_scan(bad, where):
    """NaN, inf or huge values (in one key, or in some queries): the batched search equals the
    exact scan of one row at a time, bit for bit."""
    generator = torch.Generator().manual_seed(2)
    keys = torch.rand((1000, 32), generator=generator)
    queries = torch.rand((N_QUERIES, 32), generator=generator)
    if where == "key":
        keys[123, 5] = bad
    else:
        queries[[0, 7, 21], 3] = bad
    packed = kernels.pack(keys)
    got = kernels.l1_topk(queries, packed, keys.shape[0], 10, n_threads=1)
    expected = one_row_at_a_time(queries, packed, keys.shape[0], 10)
    assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])
    finite_rows = queries.isfinite().all(1) & (queries.abs().sum(1) < 1e30)
    if where == "query":  # the other rows still agree with the reference
        reference = kernels.reference_l1_topk(queries[finite_rows], keys, 10)
        assert torch.equal(got[0][finite_rows], reference[0]) and torch.equal(got[1][finite_rows], reference[1])


@needs_kernels
@pytest.mark.parametrize("n_keys", [0, 1, 9, 16, 17, 250])
def test_fewer_keys_than_width_and_partial_blocks(n_keys):
    generator = torch.Generator().manual_seed(n_keys)
    keys = torch.rand((n_keys, 32), generator=generator)
    queries = torch.rand((N_QUERIES, 32), generator=generator)
    assert_same_as_reference(queries, keys, 16)
    assert_same_as_reference(queries, keys, 10)


@needs_kernels
def test_rows_in_several_chunks():
    """More rows than the filter keeps state for at once (320): the chunks scan the keys in turn."""
    keys, queries = near_ties(700, 16, per_query=3, n_far=600, scale=1.0, seed=4)
    assert_same_as_reference(queries, keys, 10)


@needs_kernels
def test_queries_split_between_threads():
    """A call large enough for two threads: each filters its own rows (20 of them)."""
    keys, queries = near_ties(N_QUERIES, 32, per_query=20, n_far=4200, scale=1.0, seed=9)
    packed = kernels.pack(keys)
    assert N_QUERIES * keys.shape[0] * 32 >= kernels._SMALL_WORK
    expected = kernels.reference_l1_topk(queries, keys, 11)
    got = kernels.l1_topk(queries, packed, keys.shape[0], 11, n_threads=2)
    assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])


@needs_kernels
@pytest.mark.parametrize("dim", [32, 8])
def test_most_rows_falling_back_end_the_filter_for_all(dim):
    """21 of the 40 rows find 66 copies of their nearest key in the first tile of keys (more than
    their kept lists hold): after that tile every row is searched exactly, the others from their
    kept keys so far and the keys after the tile."""
    generator = torch.Generator().manual_seed(dim)
    queries = torch.rand((N_QUERIES, dim), generator=generator)
    tied = queries[:21] + 0.01
    first = torch.cat([tied.repeat(66, 1), torch.rand((100, dim), generator=generator) + 0.02])
    first = first[torch.randperm(first.shape[0], generator=generator)]
    tile = 192 * 1024 // (dim * 16 * 4) * 16  # knn.c's TILE_BYTES in keys
    assert first.shape[0] <= tile
    keys = torch.cat(
        [
            first,
            torch.rand((tile - first.shape[0], dim), generator=generator) + 3,
            queries[21:] + 0.005,  # the others' nearest, just after the tile
            torch.rand((3000, dim), generator=generator) * 1.5 - 0.2,
        ]
    )
    for width in (1, 10, 16):
        assert_same_as_reference(queries, keys, width)
