"""Matchers against a brute-force L1 reference, tie-breaking, validation, chunking (docs/design.md §4, §7, §8)."""

from __future__ import annotations

import doctest
from collections.abc import Callable

import faiss
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import lazyq_torch.matchers
import lazyq_torch.native
import lazyq_torch.matchers.cdist
from lazyq_torch.matchers import (
    MATCHERS,
    AutoMatcher,
    CdistMatcher,
    FaissFlatMatcher,
    FaissIVFMatcher,
    KernelIVFMatcher,
    KernelMatcher,
    Matcher,
    make_matcher,
)
from lazyq_torch.matchers.cdist import block_shape
from lazyq_torch.testing import check_matcher, check_search_result, reference_distances

# Every exact matcher, built on a device (FAISS ignores it: its results follow the queries).
# IVF with nprobe = nlist scans every list and must be exact. One thread: tiny searches with two
# stall when the other core is busy (docs/design.md §8), which would make the suite slow, not wrong.
EXACT: dict[str, Callable[..., Matcher]] = {
    "cdist": lambda device, **kw: CdistMatcher(device=device, n_threads=1, **kw),
    "cdist_chunked": lambda device, **kw: CdistMatcher(device=device, max_block_bytes=300, n_threads=1, **kw),
    "kernel": lambda device, **kw: KernelMatcher(n_threads=1, **kw),
    "faiss_flat": lambda device, **kw: FaissFlatMatcher(n_threads=1, **kw),
    "faiss_ivf": lambda device, **kw: FaissIVFMatcher(nlist=4, nprobe=4, n_threads=1, **kw),
    "kernel_ivf": lambda device, **kw: KernelIVFMatcher(nlist=4, nprobe=4, min_points_per_list=4, n_threads=1, **kw),
    "auto": lambda device, **kw: AutoMatcher(device=device, n_threads=1, **kw),
}


@pytest.fixture(params=sorted(EXACT))
def make(request, device) -> Callable[..., Matcher]:
    """Factory of one exact matcher on ``device``: ``make(tie_break=..., seed=...)``; its
    ``name`` attribute is the key in ``EXACT``."""

    def factory(**kw) -> Matcher:
        return EXACT[request.param](device, **kw)

    factory.name = request.param
    return factory


def _data(kind: str, n_keys: int, dim: int, n_queries: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Keys (N, D) and queries (B, D): uniform, or drawn from 3 distinct vectors and zero rows."""
    generator = torch.Generator().manual_seed(seed)
    if kind == "random":
        return torch.rand((n_keys, dim), generator=generator), torch.rand((n_queries, dim), generator=generator)
    distinct = torch.cat([torch.zeros(1, dim), torch.rand((3, dim), generator=generator).round(decimals=1)])
    # Half the keys are the zero "nothing sensed" situation.
    choice = torch.randint(0, 4, (n_keys,), generator=generator).masked_fill(
        torch.rand(n_keys, generator=generator) < 0.5, 0
    )
    query_choice = torch.randint(0, 4, (n_queries,), generator=generator)
    return distinct[choice], distinct[query_choice]


# --- conformance -------------------------------------------------------------------------------


@pytest.mark.parametrize("tie_break", ["random", "index"])
def test_check_matcher_passes(make, device, tie_break):
    check_matcher(lambda: make(tie_break=tie_break, seed=3), device=device)


def test_check_matcher_approximate_ivf(device):
    check_matcher(
        lambda: FaissIVFMatcher(nlist=8, nprobe=1, min_points_per_list=4, n_threads=1), device=device, exact=False
    )


@pytest.mark.parametrize("tie_break", ["random", "index"])
def test_check_matcher_approximate_kernel_ivf(device, tie_break):
    check_matcher(
        lambda: KernelIVFMatcher(nlist=8, nprobe=2, min_points_per_list=4, n_threads=1, tie_break=tie_break),
        device=device,
        exact=False,
    )


# --- brute force ---------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["random", "ties"])
@pytest.mark.parametrize("dim", [16, 32])
@pytest.mark.parametrize("n_queries", [1, 50])
@pytest.mark.parametrize("k", [1, 7, "N", "N+5"])
def test_against_brute_force(make, device, kind, dim, n_queries, k):
    n_keys = 120
    k = {"N": n_keys, "N+5": n_keys + 5}.get(k, k)
    keys, queries = _data(kind, n_keys, dim, n_queries, seed=dim + n_queries)
    keys, queries = keys.to(device), queries.to(device)
    matcher = make()
    matcher.add(keys)
    distances, indices = matcher.search(queries, k)
    check_search_result(kind, keys, queries, k, distances, indices)


@pytest.mark.parametrize("k", [1, 4])
def test_empty_database_pads(make, device, k):
    matcher = make()
    distances, indices = matcher.search(torch.rand(3, 16, device=device), k)
    assert torch.equal(distances, torch.full((3, k), float("inf"), device=device))
    assert torch.equal(indices, torch.full((3, k), -1, dtype=torch.int64, device=device))


def test_empty_add_fixes_dim(make, device):
    matcher = make()
    matcher.add(torch.zeros(0, 16, device=device))
    assert (matcher.ntotal, matcher.dim) == (0, 16)
    with pytest.raises(ValueError, match="16"):
        matcher.search(torch.zeros(1, 8, device=device), 1)


def test_faiss_l1_distances_are_true_l1():
    """FAISS METRIC_L1 returns sums of absolute differences, not squares (checked on raw FAISS)."""
    keys, queries = _data("random", 500, 32, 20, seed=1)
    index = faiss.IndexFlat(32, faiss.METRIC_L1)
    index.add(keys.numpy())
    distances, indices = index.search(queries.numpy(), 10)
    true = reference_distances(keys, queries).gather(1, torch.from_numpy(indices))
    np.testing.assert_allclose(distances, true.numpy(), rtol=1e-5)
    np.testing.assert_allclose(
        distances, reference_distances(keys, queries).sort(dim=1).values[:, :10].numpy(), rtol=1e-5
    )


@pytest.mark.parametrize("backend", ["cdist", "faiss_flat", "faiss_ivf", "kernel_ivf"])
def test_duplicate_keys_give_bit_equal_distances(backend, device):
    """Exact tie detection compares floats with ==: duplicates must not differ in the last bit."""
    generator = torch.Generator().manual_seed(2)
    distinct = torch.rand((5, 32), generator=generator) * 10
    choice = torch.randint(0, 5, (300,), generator=generator)
    queries = torch.rand((30, 32), generator=generator) * 10
    matcher = make_matcher(backend, tie_break="index", **({"device": device} if backend == "cdist" else {}))
    matcher.add(distinct[choice].to(device))
    distances, indices = matcher.search(queries.to(device), 300)
    distances, copy_of = distances.cpu(), choice[indices.cpu()]
    # Per query and distinct key, the largest and the smallest distance of its copies.
    largest = torch.full((30, 5), -1.0).scatter_reduce(1, copy_of, distances, "amax")
    smallest = torch.full((30, 5), float("inf")).scatter_reduce(1, copy_of, distances, "amin")
    assert torch.equal(largest, smallest), "copies of one key got different distances"


# --- ties ---------------------------------------------------------------------------------------

N_COPIES, K = 50, 5


def _copies(device: str) -> tuple[torch.Tensor, torch.Tensor]:
    """50 identical keys (indices 3..52) after 3 far ones, and their situation as a query."""
    generator = torch.Generator().manual_seed(11)
    situation = torch.rand((1, 16), generator=generator)
    keys = torch.cat([torch.rand((3, 16), generator=generator) + 4.0, situation.repeat(N_COPIES, 1)])
    return keys.to(device), situation.to(device)


def test_random_ties_vary_and_are_uniform(make, device):
    keys, situation = _copies(device)
    matcher = make(seed=0)
    matcher.add(keys)
    picks = torch.stack([matcher.search(situation, K)[1][0].cpu() for _ in range(200)])
    subsets = {tuple(sorted(row)) for row in picks.tolist()}
    assert len(subsets) > 190, "repeated searches must draw new subsets"
    assert bool(((picks >= 3) & (picks < 3 + N_COPIES)).all())
    counts = torch.bincount(picks.flatten() - 3, minlength=N_COPIES).double()
    expected = picks.numel() / N_COPIES  # 20
    chi_square = float(((counts - expected) ** 2 / expected).sum())
    # 49 degrees of freedom: mean 49, sd 10; 130 is beyond 8 sd, yet a biased rule fails it.
    assert chi_square < 130, f"tied keys not chosen uniformly: {counts.tolist()}"


def test_random_ties_order_within_row_is_uniform(make, device):
    keys, situation = _copies(device)
    matcher = make(seed=1)
    matcher.add(keys)
    _, indices = matcher.search(situation.repeat(2000, 1), K)
    first = torch.bincount(indices[:, 0].cpu() - 3, minlength=N_COPIES).double()
    chi_square = float(((first - 40) ** 2 / 40).sum())
    assert chi_square < 130, f"first place not uniform among the tied keys: {first.tolist()}"
    assert not bool((indices[:, 1:] > indices[:, :-1]).all()), "tied entries came back in index order"


def test_random_ties_reproducible_from_seed(make, device):
    keys, situation = _copies(device)
    queries = situation.repeat(20, 1)
    results = []
    for seed in (4, 4, 5):
        matcher = make(seed=seed)
        matcher.add(keys)
        results.append(torch.cat([matcher.search(queries, K)[1], matcher.search(queries, K)[1]]))
    assert torch.equal(results[0], results[1])
    assert not torch.equal(results[0], results[2])


def test_search_generator_overrides_own(make, device):
    keys, situation = _copies(device)
    queries = situation.repeat(20, 1)
    matcher = make(seed=0)
    matcher.add(keys)
    first = matcher.search(queries, K, generator=torch.Generator().manual_seed(9))[1]
    second = matcher.search(queries, K, generator=torch.Generator().manual_seed(9))[1]
    assert torch.equal(first, second)


def test_index_ties_take_lowest_indices(make, device):
    keys, situation = _copies(device)
    matcher = make(tie_break="index")
    matcher.add(keys)
    distances, indices = matcher.search(situation.repeat(4, 1), K)
    assert torch.equal(indices.cpu(), torch.arange(3, 3 + K).repeat(4, 1))
    assert bool((distances == 0).all())


def test_random_ties_reach_every_tied_entry_of_a_large_tie(make, device):
    """5000 zero keys tie for a zero query: the picks must spread over all of them, not over
    the first few hundred a backend happens to return (raw FAISS returns them in index order)."""
    if make.name == "cdist_chunked":
        pytest.skip("300-byte blocks make 1000 x 6000 slow; chunking is covered by test_chunked_equals_unchunked")
    generator = torch.Generator().manual_seed(3)
    keys = torch.cat([torch.rand((1000, 16), generator=generator) + 0.5, torch.zeros(5000, 16)])
    matcher = make(seed=2)
    matcher.add(keys.to(device))
    distances, indices = matcher.search(torch.zeros(1000, 16, device=device), K)
    assert bool((distances == 0).all())
    picks = indices.cpu().flatten() - 1000
    assert bool((picks >= 0).all())
    histogram = torch.histc(picks.double(), bins=10, min=0, max=5000)  # 500 expected per bin, sd 21
    assert bool((histogram > 400).all()), histogram.tolist()


def test_ties_inside_row_with_nearer_entries(make, device):
    """Entries nearer than the tied k-th distance are always returned, first."""
    keys = torch.cat([torch.full((1, 4), 0.25), torch.zeros(30, 4), torch.full((1, 4), 0.75)])
    matcher = make(seed=0)
    matcher.add(keys.to(device))
    distances, indices = matcher.search(torch.full((200, 4), 0.25, device=device), 4)
    assert bool((indices[:, 0] == 0).all()) and bool((distances[:, 0] == 0).all())
    assert bool((distances[:, 1:] == 1.0).all())
    assert bool(((indices[:, 1:] >= 1) & (indices[:, 1:] <= 30)).all())
    assert len(set(indices[:, 1].tolist())) > 20


# --- validation ---------------------------------------------------------------------------------

BAD_INPUTS = {
    "add wrong D": (lambda m, dev: m.add(torch.rand(3, 9, device=dev)), "8"),
    "search wrong D": (lambda m, dev: m.search(torch.rand(3, 9, device=dev), 1), "8"),
    "add 1-D": (lambda m, dev: m.add(torch.rand(8, device=dev)), "2-D"),
    "search 3-D": (lambda m, dev: m.search(torch.rand(2, 2, 8, device=dev), 1), "2-D"),
    "NaN key": (lambda m, dev: m.add(torch.tensor([[float("nan")] * 8], device=dev)), "NaN"),
    "inf key": (lambda m, dev: m.add(torch.tensor([[0.0] * 7 + [float("inf")]], device=dev)), "infinite"),
    "float64 overflow key": (lambda m, dev: m.add(np.full((1, 8), 1e300)), "infinite"),
    "NaN query": (lambda m, dev: m.search(torch.tensor([[float("nan")] * 8], device=dev), 1), "NaN"),
    "-inf query": (lambda m, dev: m.search(torch.tensor([[float("-inf")] * 8], device=dev), 1), "infinite"),
    "k = 0": (lambda m, dev: m.search(torch.rand(1, 8, device=dev), 0), "k"),
    "k < 0": (lambda m, dev: m.search(torch.rand(1, 8, device=dev), -2), "k"),
    "k float": (lambda m, dev: m.search(torch.rand(1, 8, device=dev), 2.5), "k"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_rejects_bad_input(make, device, case):
    action, word = BAD_INPUTS[case]
    matcher = make()
    matcher.add(torch.rand(10, 8, device=device))
    with pytest.raises(ValueError, match=word):
        action(matcher, device)
    assert matcher.ntotal == 10


@pytest.mark.parametrize("name", sorted(MATCHERS))
def test_rejects_unknown_tie_break(name):
    with pytest.raises(ValueError, match="tie_break"):
        make_matcher(name, tie_break="first")


def test_make_matcher_names():
    assert sorted(MATCHERS) == ["auto", "cdist", "faiss_flat", "faiss_ivf", "kernel", "kernel_ivf"]
    assert isinstance(make_matcher("faiss_ivf", nlist=3, nprobe=2), FaissIVFMatcher)
    assert isinstance(make_matcher("kernel_ivf", nlist=3, nprobe=2), KernelIVFMatcher)
    with pytest.raises(ValueError, match="faiss_flat"):
        make_matcher("kdtree")


# --- devices and inputs -------------------------------------------------------------------------


def test_numpy_inputs_and_result_device(make, device):
    keys, queries = _data("random", 40, 16, 6, seed=5)
    matcher = make(tie_break="index")
    matcher.add(keys.numpy().astype(np.float64))
    from_numpy = matcher.search(queries.numpy(), 3)
    from_tensor = matcher.search(queries.to(device), 3)
    assert from_numpy[0].device.type == "cpu"
    assert from_tensor[0].device.type == torch.device(device).type
    assert torch.equal(from_numpy[1], from_tensor[1].cpu())


def test_cdist_keeps_keys_on_their_device(device):
    matcher = CdistMatcher()
    matcher.add(torch.rand(5, 3, device=device))
    rng = np.random.default_rng(0)
    matcher.add(rng.random((2, 3)))  # moved to the first keys' device
    assert matcher.keys.device.type == torch.device(device).type
    assert matcher.keys.shape == (7, 3)
    distances, _ = matcher.search(rng.random((2, 3)), 2)
    assert distances.device.type == "cpu"


@pytest.mark.parametrize("kernels", ["on", "off"])
def test_auto_rule(device, kernels):
    """CPU keys: the compiled kernel where it builds, else FAISS flat; accelerator keys: cdist."""
    lazyq_torch.native.set_enabled(kernels == "on")
    try:
        matcher = AutoMatcher()
        assert matcher.backend is None
        matcher.add(torch.rand(4, 3, device=device))
        on_cpu_kernel = kernels == "on" and lazyq_torch.matchers.kernels.available()
        expected = (KernelMatcher if on_cpu_kernel else FaissFlatMatcher) if device == "cpu" else CdistMatcher
        assert type(matcher.backend) is expected
        assert AutoMatcher(kernel=False).capabilities.engine == "faiss"  # no device given: CPU
        matcher.reset()
        assert matcher.backend is None
    finally:
        lazyq_torch.native.set_enabled(True)


# --- cdist chunking -----------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["random", "ties"])
@pytest.mark.parametrize("max_block_bytes", [40, 400, 4000])
def test_chunked_equals_unchunked(device, kind, max_block_bytes):
    keys, queries = _data(kind, 97, 16, 23, seed=8)
    whole, chunked = (
        CdistMatcher(device=device, tie_break="index"),
        CdistMatcher(device=device, tie_break="index", max_block_bytes=max_block_bytes),
    )
    whole.add(keys)
    chunked.add(keys)
    for k in (1, 10, 97, 100):
        expected, got = whole.search(queries, k), chunked.search(queries, k)
        assert torch.equal(expected[0], got[0]) and torch.equal(expected[1], got[1]), f"k={k}"


def test_block_shape_bounds_memory():
    budget = 256 * 2**20
    rows, columns = block_shape(100_000, 200_000, budget)
    assert columns == 200_000 and rows * columns * 4 <= budget and rows >= 1
    rows, columns = block_shape(5, 10**9, budget)
    assert rows == 1 and columns * 4 <= budget
    assert block_shape(3, 10, 1) == (1, 1)


def test_search_never_materialises_beyond_budget(monkeypatch):
    """Record every distance block torch.cdist produces during a search."""
    sizes = []
    original = torch.cdist

    def recording_cdist(*args, **kwargs):
        block = original(*args, **kwargs)
        sizes.append(block.numel() * block.element_size())
        return block

    monkeypatch.setattr(torch, "cdist", recording_cdist)
    keys, queries = _data("random", 3000, 16, 200, seed=9)
    matcher = CdistMatcher(max_block_bytes=100_000)
    matcher.add(keys)
    distances, _ = matcher.search(queries, 10)
    assert max(sizes) <= 100_000 and len(sizes) > 20
    assert torch.allclose(distances, reference_distances(keys, queries).sort(dim=1).values[:, :10].float(), rtol=1e-5)


# --- FAISS specifics ----------------------------------------------------------------------------


def test_ivf_trains_on_add_when_enough_points():
    matcher = FaissIVFMatcher(nlist=4, nprobe=2, min_points_per_list=10)
    matcher.add(torch.rand(39, 8))
    assert matcher.effective_nlist is None  # 39 < 4 * 10: still buffered
    matcher.add(torch.rand(1, 8))
    assert (matcher.effective_nlist, matcher.effective_nprobe) == (4, 2)
    matcher.add(torch.rand(5, 8))
    assert matcher.ntotal == 45
    _, indices = matcher.search(torch.rand(3, 8), 45)
    assert int((indices >= 0).sum(dim=1).max()) <= 45


def test_ivf_with_few_keys_reduces_nlist():
    matcher = FaissIVFMatcher(nlist=64, nprobe=64)
    keys, queries = _data("random", 100, 16, 5, seed=4)
    matcher.add(keys)
    check_search_result("ivf few keys", keys, queries, 8, *matcher.search(queries, 8))
    assert (matcher.effective_nlist, matcher.effective_nprobe) == (2, 2)  # 100 // 39 lists
    matcher.reset()
    assert matcher.effective_nlist is None and matcher.ntotal == 0


@pytest.mark.parametrize("make_threaded", [lambda: FaissFlatMatcher(n_threads=1), lambda: CdistMatcher(n_threads=1)])
def test_n_threads_restores_global_setting(make_threaded):
    before = (faiss.omp_get_max_threads(), torch.get_num_threads())
    matcher = make_threaded()
    matcher.add(torch.rand(50, 4))
    matcher.search(torch.rand(3, 4), 2)
    assert (faiss.omp_get_max_threads(), torch.get_num_threads()) == before


# --- property -----------------------------------------------------------------------------------

_VALUES = st.one_of(
    st.sampled_from([0.0, 1.0, -1.0, 0.5, 3.25]),  # a few values: many exact duplicates and ties
    st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False, width=32),
)


@st.composite
def _problems(draw):
    dim = draw(st.integers(1, 5))
    n_keys = draw(st.integers(0, 30))
    n_queries = draw(st.integers(1, 4))
    keys = draw(st.lists(st.lists(_VALUES, min_size=dim, max_size=dim), min_size=n_keys, max_size=n_keys))
    queries = draw(st.lists(st.lists(_VALUES, min_size=dim, max_size=dim), min_size=n_queries, max_size=n_queries))
    if keys and draw(st.booleans()):
        queries[0] = keys[draw(st.integers(0, n_keys - 1))]  # a query equal to a key
    k = draw(st.integers(1, n_keys + 3))
    return torch.tensor(keys, dtype=torch.float32).reshape(n_keys, dim), torch.tensor(queries, dtype=torch.float32), k


@pytest.mark.parametrize("name", ["cdist", "cdist_chunked", "kernel", "faiss_flat", "faiss_ivf", "kernel_ivf", "auto"])
@settings(max_examples=25, deadline=None)
@given(problem=_problems())
def test_property_matches_brute_force(name, problem):
    keys, queries, k = problem
    matcher = EXACT[name]("cpu")
    matcher.add(keys)
    check_search_result(name, keys, queries, k, *matcher.search(queries, k))


# --- the checker itself -------------------------------------------------------------------------


class _SquaredDistances(CdistMatcher):
    def search(self, queries, k, generator=None):
        distances, indices = super().search(queries, k, generator)
        return distances**2, indices


class _IndexOrderTies(CdistMatcher):
    """Claims random tie-breaking, breaks ties by index."""

    def search(self, queries, k, generator=None):
        self.tie_break = "index"
        try:
            return super().search(queries, k, generator)
        finally:
            self.tie_break = "random"


class _NoFiniteCheck(CdistMatcher):
    def add(self, keys):
        keys = torch.as_tensor(keys, dtype=torch.float32)
        if keys.ndim != 2:
            raise ValueError("keys must be 2-D")
        if self._dim is None:
            self._dim = keys.shape[1]
        if keys.shape[1] != self._dim:
            raise ValueError(f"keys must have shape (N, {self._dim})")
        self._add(keys)
        self._ntotal += keys.shape[0]


class _NoPadding(CdistMatcher):
    def search(self, queries, k, generator=None):
        distances, indices = super().search(queries, k, generator)
        real = max(1, min(k, self.ntotal))
        return distances[:, :real], indices[:, :real]


class _FirstBoundaryOnly(CdistMatcher):
    """Shuffles the raw top-k but never looks past it: tied entries beyond k are never chosen."""

    def search(self, queries, k, generator=None):
        self.tie_break = "index"
        try:
            distances, indices = super().search(queries, k, generator)
        finally:
            self.tie_break = "random"
        permutation = torch.rand(indices.shape, generator=self.generator).argsort(dim=1)
        distances, indices = distances.gather(1, permutation), indices.gather(1, permutation)
        distances, order = distances.sort(dim=1, stable=True)
        return distances, indices.gather(1, order)


@pytest.mark.parametrize(
    ("broken", "message"),
    [
        (_SquaredDistances, "true distances"),
        (_IndexOrderTies, "tie-break random"),
        (_NoFiniteCheck, "NaN in keys"),
        (_NoPadding, "shape"),
        (_FirstBoundaryOnly, "tie-break random"),
    ],
)
def test_check_matcher_catches_violations(broken, message):
    with pytest.raises(AssertionError, match=message):
        check_matcher(lambda: broken(seed=0))


def test_docstring_examples():
    for module in (lazyq_torch.matchers, lazyq_torch.matchers.cdist):
        failures, attempted = doctest.testmod(module)
        assert attempted > 0 and failures == 0


def _tied_raw_search(n_rows: int):
    """A raw search over 9 keys: keys 0, 1 at distances 0.1, 0.2, keys 2..8 tied at 0.5."""
    row = torch.tensor([0.1, 0.2] + [0.5] * 7)

    def raw_search(queries, width):
        return row[:width].expand(queries.shape[0], width).clone(), torch.arange(width).expand(
            queries.shape[0], width
        ).clone()

    return raw_search, torch.zeros(n_rows, 3)


def test_random_ties_draw_uniform_subsets_and_orders():
    """2 nearer entries always kept, then 3 of 7 tied ones: each of the C(7, 3) = 35 subsets
    equally likely, and each tied key equally likely in each of the 3 tied slots."""
    from lazyq_torch.matchers.ties import search_with_ties

    n_rows = 7000
    raw_search, queries = _tied_raw_search(n_rows)
    distances, indices = search_with_ties(
        raw_search, queries, 5, 9, tie_break="random", generator=torch.Generator().manual_seed(0)
    )
    assert bool((indices[:, :2] == torch.tensor([0, 1])).all())
    assert torch.equal(distances, torch.tensor([0.1, 0.2, 0.5, 0.5, 0.5]).expand(n_rows, 5))
    tied = indices[:, 2:].sort(dim=1).values
    assert bool(((tied >= 2) & (tied < 9)).all()) and bool((tied[:, 1:] > tied[:, :-1]).all())
    codes = (1 << (tied - 2)).sum(dim=1)
    counts = torch.bincount(codes, minlength=128)[torch.unique(codes)].double()
    assert counts.numel() == 35
    chi_square = float(((counts - n_rows / 35) ** 2 / (n_rows / 35)).sum())
    assert chi_square < 100, counts.tolist()  # 34 degrees of freedom
    for slot in range(2, 5):
        per_key = torch.bincount(indices[:, slot] - 2, minlength=7).double()
        chi_square = float(((per_key - n_rows / 7) ** 2 / (n_rows / 7)).sum())
        assert chi_square < 40, (slot, per_key.tolist())  # 6 degrees of freedom


def test_random_ties_follow_the_documented_keys():
    """Row r keeps its first k entries by (distance, key(r, i), index), with the keys of
    counter_hash and the seeds of one (2,) draw from the generator per call."""
    from lazyq_torch.matchers.ties import search_with_ties
    from lazyq_torch.hashing import counter_hash

    raw_search, queries = _tied_raw_search(50)
    generator = torch.Generator().manual_seed(4)
    _, indices = search_with_ties(raw_search, queries, 5, 9, tie_break="random", generator=generator)
    replay = torch.Generator().manual_seed(4)
    seed_a, seed_b = torch.randint(0, 2**32, (2,), generator=replay, dtype=torch.int64).tolist()
    assert torch.equal(generator.get_state(), replay.get_state())  # exactly one draw per call
    rows, entries = torch.arange(50)[:, None], torch.arange(9)[None, :]
    keys = (counter_hash(seed_a, rows, entries) << 31) | (counter_hash(seed_b, rows, entries) >> 1)
    tied_order = keys[:, 2:].argsort(dim=1) + 2
    assert torch.equal(indices[:, 2:], tied_order[:, :3])
    assert torch.equal(indices[:, :2], torch.tensor([0, 1]).expand(50, 2))


def test_boundary_selection_keeps_no_chunk_of_candidates_alive(monkeypatch):
    """Rows sharing a wide tie list (every "nothing sensed" query of a memory) are ordered a chunk
    at a time within max_bytes; only each row's k survive a chunk, not the (chunk, L) lists (a B =
    100k x N = 200k search held ~14 GB when the kept k were views of the chunks)."""
    import gc
    import weakref

    from lazyq_torch.matchers import ties

    n_lists, width, k, n_rows = 3, 500, 4, 90
    generator = torch.Generator().manual_seed(0)
    distances = torch.zeros(n_lists, width)  # every candidate tied at distance 0
    indices = torch.stack([torch.randperm(1000, generator=generator)[:width] for _ in range(n_lists)])
    owner = torch.arange(n_rows) % n_lists
    rows = torch.arange(n_rows)
    seeds = ties.draw_tie_seeds(generator)
    chunks: list[weakref.ref] = []
    alive_at_each_chunk: list[int] = []
    order_rows = ties.order_rows

    def recording(d, i, *args):
        gc.collect()
        alive_at_each_chunk.append(sum(ref() is not None for ref in chunks))
        out = order_rows(d, i, *args)
        chunks.extend(weakref.ref(t) for t in out)
        return out

    monkeypatch.setattr(ties, "order_rows", recording)
    max_bytes = 10 * ties._BYTES_PER_CANDIDATE * width  # 10 rows per chunk
    got_d, got_i = ties._select_at_boundary(distances, indices, owner, rows, k, "random", seeds, max_bytes)
    assert len(alive_at_each_chunk) == n_rows // 10
    assert max(alive_at_each_chunk) <= 2  # at most the chunk just ordered, never the earlier ones
    # and the same rows as one chunk of everything
    monkeypatch.setattr(ties, "order_rows", order_rows)
    want_d, want_i = ties._select_at_boundary(distances, indices, owner, rows, k, "random", seeds, 1 << 30)
    assert torch.equal(got_d, want_d) and torch.equal(got_i, want_i) and got_i.shape == (n_rows, k)


@pytest.mark.skipif(not lazyq_torch.matchers.kernels.available(), reason="compiled kernels not built")
@pytest.mark.parametrize("k", [1, 3, 10])
def test_wide_tie_lists_selected_from_dense_rows_equal_the_sorted_lists(k):
    """A list of at least 1/16 of the keys is selected by the compiled pass over dense rows (+inf
    off the list): the same rows as each row sorting its own copy, padding and near entries too."""
    from lazyq_torch.matchers import ties

    generator = torch.Generator().manual_seed(k)
    n_keys, width, n_lists, n_rows = 400, 60, 4, 50
    indices = torch.stack([torch.randperm(n_keys, generator=generator)[:width] for _ in range(n_lists)])
    distances = torch.full((n_lists, width), 2.0)  # the tied boundary
    distances[:, : k // 2] = torch.rand(n_lists, k // 2, generator=generator)  # nearer entries, all kept
    distances[1, -5:], indices[1, -5:] = float("inf"), -1  # a padded list
    distances, order = distances.sort(dim=1, stable=True)
    indices = indices.gather(1, order)
    owner = torch.randint(0, n_lists, (n_rows,), generator=generator)
    rows = torch.randperm(1000, generator=generator)[:n_rows]
    seeds = ties.draw_tie_seeds(generator)
    for max_bytes in (1 << 20, 4 * n_keys * 7):  # one chunk; chunks of 7 rows
        dense = ties._select_at_boundary(distances, indices, owner, rows, k, "random", seeds, max_bytes, n_keys)
        sorted_ = ties._select_at_boundary(distances, indices, owner, rows, k, "random", seeds, max_bytes)
        assert torch.equal(dense[0], sorted_[0]) and torch.equal(dense[1], sorted_[1])
    assert (dense[1] >= 0).all() and dense[1].shape == (n_rows, k)


@pytest.mark.skipif(not lazyq_torch.matchers.kernels.available(), reason="compiled kernels not built")
def test_wide_tie_lists_from_dense_rows_stay_within_max_bytes(monkeypatch):
    """Each chunk of the dense selection allocates its lists' dense rows, their gather in row
    order and the lists' entries: together within max_bytes (each alone was, twice over not)."""
    from lazyq_torch.matchers import kernel_ties, ties

    generator = torch.Generator().manual_seed(3)
    n_keys, width, n_lists, n_rows, k = 600, 80, 40, 60, 3
    indices = torch.stack([torch.randperm(n_keys, generator=generator)[:width] for _ in range(n_lists)])
    distances = torch.full((n_lists, width), 1.0)
    owner = torch.arange(n_rows) % n_lists  # up to one list per row in a chunk
    rows = torch.arange(n_rows)
    seeds = ties.draw_tie_seeds(generator)
    chunk_bytes: list[int] = []
    full, select = torch.full, kernel_ties.select_ties

    def recording_full(size, value, **kwargs):
        out = full(size, value, **kwargs)
        if len(size) == 2 and size[1] == n_keys:
            chunk_bytes.append(out.numel() * out.element_size())  # a chunk's dense rows of its lists
        return out

    def recording_select(dense, *args):
        lists = chunk_bytes[-1] // (4 * n_keys)
        chunk_bytes[-1] += dense.numel() * dense.element_size() + 12 * width * lists
        return select(dense, *args)

    monkeypatch.setattr(torch, "full", recording_full)
    monkeypatch.setattr(kernel_ties, "select_ties", recording_select)
    max_bytes = 10 * 4 * n_keys  # 10 dense rows
    got = ties._select_at_boundary(distances, indices, owner, rows, k, "random", seeds, max_bytes, n_keys)
    monkeypatch.undo()
    assert len(chunk_bytes) > 1 and max(chunk_bytes) <= max_bytes
    want = ties._select_at_boundary(distances, indices, owner, rows, k, "random", seeds, max_bytes)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
