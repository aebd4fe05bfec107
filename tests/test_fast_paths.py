"""Every fast path against its reference, bit for bit (docs/design.md §8; benchmarks/README.md).

* the compiled L1 kernels (:mod:`lazyq_torch.matchers.kernels`) against the torch reference that
  sums in the same order, for every width regime (sorted lists, heaps, dense sorts, thread splits);
* the kernel-backed matchers against the matcher contract;
* the lazy-Q fused kernel path against the generic path over the same kernel, random ties included;
* the compiled counter-based hash against its torch version;
* the compiled and the compacted torch sensing, and the compacted target bounce, against the
  dense formulas the simulator used before (every pair's atan2), on whole trajectories.

Tests of compiled code skip where no C compiler works.
"""

from __future__ import annotations

import math
import re
import warnings
from functools import partial

import pytest
import torch

from lazyq_torch import hashing, native
from lazyq_torch.lazy import kernel as lazy_kernel
from lazyq_torch.lazy.kernel import LazyKernel, lazy_sets
from lazyq_torch.matchers import AutoMatcher, CdistMatcher, kernels
from lazyq_torch.matchers.ties import _unique_rows
from lazyq_torch.memory import LazyMemory, explore
from lazyq_torch.policies import LazyQPolicy, RandomPolicy
from lazyq_torch.sim import CMOMMT, counter_hash, counter_uniform
from lazyq_torch.sim import cmommt
from lazyq_torch.sim.cmommt import TWO_PI, wrap_angle
from lazyq_torch.testing import check_matcher, check_search_result

needs_kernels = pytest.mark.skipif(
    not (kernels.available() and lazy_kernel.available() and hashing.library() and cmommt.library()),
    reason=f"no compiled kernels: {native.failure()}",
)


def sparse_data(n: int, dim: int, n_queries: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sensor-like keys: a third all-zero, the rest with few nonzero components on a coarse grid
    (many exact ties), and queries drawn the same way plus a few keys themselves."""
    generator = torch.Generator().manual_seed(seed)

    def draw(rows: int) -> torch.Tensor:
        values = torch.randint(0, 5, (rows, dim), generator=generator).float() / 4
        values = values * (torch.rand((rows, dim), generator=generator) < 0.15)
        return values * (torch.rand((rows, 1), generator=generator) > 0.33)

    keys = draw(n)
    queries = draw(n_queries)
    queries[: min(3, n_queries)] = keys[: min(3, n_queries)]
    return keys, queries


def uniform_data(n: int, dim: int, n_queries: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand((n, dim), generator=generator), torch.rand((n_queries, dim), generator=generator)


# --- L1 kernels -----------------------------------------------------------------------------

WIDTHS = [1, 5, 11, 16, 17, 64, 300, 2500]  # sorted lists, heaps, dense sorts (> N / 4), padding


@needs_kernels
@pytest.mark.parametrize("data", [sparse_data, uniform_data])
@pytest.mark.parametrize("dim", [1, 5, 16, 34])
@pytest.mark.parametrize("width", WIDTHS)
def test_l1_topk_equals_reference_bit_for_bit(data, dim, width):
    keys, queries = data(1203, dim, 37, seed=dim + width)
    packed = kernels.pack(keys)
    expected = kernels.reference_l1_topk(queries, keys, width)
    for n_threads in (1, 2):
        got = kernels.l1_topk(queries, packed, keys.shape[0], width, n_threads=n_threads)
        assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1]), f"threads={n_threads}"


@needs_kernels
@pytest.mark.parametrize("n_queries", [1, 3, 9])
def test_l1_topk_key_split_merges_canonically(monkeypatch, n_queries):
    """Few queries over many keys: each thread scans a key range, lists merge by (distance, index)."""
    monkeypatch.setattr(kernels, "_SMALL_WORK", 1)
    keys, queries = sparse_data(5000, 16, n_queries, seed=3)
    packed = kernels.pack(keys)
    for width in (1, 11, 40):
        expected = kernels.reference_l1_topk(queries, keys, width)
        got = kernels.l1_topk(queries, packed, keys.shape[0], width, n_threads=3)
        assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1]), width


@needs_kernels
@pytest.mark.parametrize("data", [sparse_data, uniform_data])
def test_l1_distances_equal_reference(data):
    keys, queries = data(333, 32, 21, seed=1)
    got = kernels.l1_distances(queries, kernels.pack(keys), keys.shape[0])
    assert torch.equal(got, kernels.reference_l1_distances(queries, keys))


@needs_kernels
def test_duplicate_keys_get_bit_equal_distances():
    row = torch.rand(1, 32) * 3
    keys = torch.cat([torch.rand(5, 32), row.expand(7, 32), torch.rand(9, 32), row.expand(20, 32)])
    distances = kernels.l1_distances(torch.rand(4, 32), kernels.pack(keys), keys.shape[0])
    duplicates = distances[:, [5, 6, 7, 8, 9, 10, 11] + list(range(21, 41))]
    assert (duplicates == duplicates[:, :1]).all()


@needs_kernels
def test_dense_memo_is_transparent():
    keys, queries = sparse_data(400, 8, 50, seed=5)
    packed = kernels.pack(keys)
    first = kernels.l1_topk(queries, packed, 400, 300)
    again = kernels.l1_topk(queries[10:30], packed, 400, 400)  # rows seen before: memo hits
    mixed = kernels.l1_topk(torch.cat([queries[:5], sparse_data(400, 8, 5, seed=6)[1]]), packed, 400, 350)
    fresh = kernels.reference_l1_topk(queries[10:30], keys, 400)
    assert torch.equal(first[0], kernels.reference_l1_topk(queries, keys, 300)[0])
    assert torch.equal(again[0], fresh[0]) and torch.equal(again[1], fresh[1])
    expected = kernels.reference_l1_topk(torch.cat([queries[:5], sparse_data(400, 8, 5, seed=6)[1]]), keys, 350)
    assert torch.equal(mixed[0], expected[0]) and torch.equal(mixed[1], expected[1])
    other = kernels.pack(keys + 1)  # another packed memory never hits the memo
    assert torch.equal(
        kernels.l1_topk(queries[10:30], other, 400, 400)[0], kernels.reference_l1_topk(queries[10:30], keys + 1, 400)[0]
    )


def two_kernel_searches(queries, situations, weighted, K, k, tie_break, seed):
    """The reference of lazy_sets: a kernel-backed search of the situations, then of the
    keys [s, y_c] among [s_i, y_i], each through ties.search_with_ties with its own generator."""
    from lazyq_torch.matchers.ties import search_with_ties

    n = situations.shape[0]
    keys = torch.cat([situations, weighted], dim=1)
    packed_s, packed_k = kernels.pack(situations), kernels.pack(keys)
    _, candidates = search_with_ties(
        lambda rows, width: kernels.l1_topk(rows, packed_s, n, width),
        queries,
        K,
        n,
        tie_break=tie_break,
        generator=torch.Generator().manual_seed(seed),
    )
    flat = torch.cat([queries[:, None, :].expand(-1, K, -1), weighted[candidates.clamp_min(0)]], dim=-1)
    _, similar = search_with_ties(
        lambda rows, width: kernels.l1_topk(rows, packed_k, n, width),
        flat.reshape(-1, keys.shape[1]),
        k,
        n,
        tie_break=tie_break,
        generator=torch.Generator().manual_seed(seed + 1),
    )
    return candidates, similar.reshape(queries.shape[0], K, k)


@needs_kernels
@pytest.mark.parametrize("tie_break", ["random", "index"])
@pytest.mark.parametrize(("n_entries", "K", "k"), [(300, 10, 5), (300, 3, 1), (300, 12, 17), (7, 10, 5), (40, 4, 40)])
@pytest.mark.parametrize("bound", ["none", "nearest", "any"])
def test_lazy_sets_equal_two_kernel_searches(tie_break, n_entries, K, k, bound):
    """Ties everywhere (zero rows, repeated situations and actions), K or k above N, widths
    above the sorted-list size; the neighbour bound (the true nearest keys, or any k entries)
    only prunes the scans."""
    from lazyq_torch.matchers.ties import draw_tie_seeds

    situations, queries = sparse_data(n_entries, 16, 90, seed=n_entries + K + k)
    queries = torch.cat([queries, queries[:30], torch.zeros(10, 16)])  # repeated and "nothing sensed" robots
    generator = torch.Generator().manual_seed(k)
    actions = torch.rand((n_entries, 2), generator=generator) * 2 - 1
    actions[::4] = actions[1]  # repeated actions: ties in key space
    weighted = 0.8 * actions
    keys = torch.cat([situations, weighted], dim=1)
    neighbours = None
    if bound == "nearest":
        neighbours = kernels.l1_topk(keys, kernels.pack(keys), n_entries, k)[1]
    elif bound == "any" and k <= n_entries:
        neighbours = torch.stack([torch.randperm(n_entries, generator=generator)[:k] for _ in range(n_entries)])
    rules = [
        (tie_break, draw_tie_seeds(torch.Generator().manual_seed(seed)) if tie_break == "random" else (0, 0))
        for seed in (5, 6)
    ]
    candidates, similar = lazy_sets(
        queries, situations, weighted, K, k, candidate_rule=rules[0], key_rule=rules[1], neighbours=neighbours
    )
    expected_candidates, expected_similar = two_kernel_searches(queries, situations, weighted, K, k, tie_break, 5)
    assert torch.equal(candidates, expected_candidates)
    assert torch.equal(similar, expected_similar)


@needs_kernels
@pytest.mark.parametrize("dim", [32, 64, 65])
def test_lazy_sets_skip_only_zero_components(dim):
    """The situation distances skip the components that are zero in a whole block of keys and in
    the queries (D <= 64): very sparse keys sorted so blocks share their few components, signed
    zeros, a component used by one key only; D = 65 takes the dense loop. Same sets either way."""
    generator = torch.Generator().manual_seed(dim)
    n = 200
    situations = torch.zeros(n, dim)
    columns = torch.randint(0, 4, (n,), generator=generator).sort().values * (dim // 4)
    values = torch.randint(1, 5, (n,), generator=generator).float() / 4
    situations[torch.arange(n), columns] = values * (torch.rand(n, generator=generator) > 0.4)
    situations[::9] = -0.0  # negative zeros equal +0
    situations[n - 1, dim - 1] = 0.5  # a component only the last block has
    queries = situations[torch.randint(0, n, (60,), generator=generator)].clone()
    queries[::5, dim // 2 + 1] = 0.25  # a component no key has
    queries[::7] = -0.0
    weighted = torch.rand((n, 2), generator=generator) - 0.5
    from lazyq_torch.matchers.ties import draw_tie_seeds

    rules = [("random", draw_tie_seeds(torch.Generator().manual_seed(seed))) for seed in (5, 6)]
    candidates, similar = lazy_sets(queries, situations, weighted, 10, 5, candidate_rule=rules[0], key_rule=rules[1])
    expected_candidates, expected_similar = two_kernel_searches(queries, situations, weighted, 10, 5, "random", 5)
    assert torch.equal(candidates, expected_candidates)
    assert torch.equal(similar, expected_similar)


@needs_kernels
@pytest.mark.parametrize(
    ("aggregator", "set_size", "situation_dim"), [("min", 5, None), ("mean", 3, None), ("max", 1, 16)]
)
def test_act_in_one_call_equals_decide(team_memory, aggregator, set_size, situation_dim):
    """act()'s per-step path (LazyKernel.choose: the decision and the chosen actions in one call)
    returns decide()'s actions and draws the same seeds, step after step; NaN is refused."""
    fast = LazyQPolicy(team_memory, aggregator=aggregator, set_size=set_size, situation_dim=situation_dim, seed=3)
    reference = LazyQPolicy(team_memory, aggregator=aggregator, set_size=set_size, situation_dim=situation_dim, seed=3)
    sim = CMOMMT(6, 5, 8, arena_radius=2.5, seed=1)
    situations = sim.reset()
    for _ in range(12):
        actions = fast.act(situations)
        assert fast.backend.chooses_in_one_call(30)  # the per-step path ran
        expected, _ = reference.decide(situations.reshape(-1, situations.shape[-1])[:, : reference.memory.dim])
        assert torch.equal(actions, expected.reshape(6, 5, 2))
        situations = sim.step(actions).situations
    bad = situations.clone()
    bad[2, 1, 4] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        fast.act(bad)


@needs_kernels
@pytest.mark.parametrize(
    ("n", "K", "k"), [(300, 10, 5), (300, 10, 1), (300, 4, 3), (300, 12, 17), (7, 10, 5), (4, 3, 5)]
)
@pytest.mark.parametrize("levels", [3, 6])
def test_choose_equals_the_searched_decision(n, K, k, levels):
    """LazyKernel.choose (min: candidates whose bound cannot beat the best so far are not
    searched) picks search()'s comparator choice, on sparse tied situations, repeated actions and
    skewed utilities of several levels (few entries above each level, as rewards are)."""
    from lazyq_torch.matchers.ties import draw_tie_seeds

    situations, queries = sparse_data(n, 16, 150, seed=K + k + levels)
    queries = torch.cat([queries, queries[:40], torch.zeros(12, 16)])
    generator = torch.Generator().manual_seed(levels)
    actions = torch.rand((n, 2), generator=generator) * 2 - 1
    actions[::5] = actions[min(2, n - 1)]
    weights = torch.tensor([0.5**i for i in range(levels)])
    utilities = (torch.multinomial(weights, n, replacement=True, generator=generator).float() - 1) * 0.5
    keys = torch.cat([situations, actions], dim=1)
    for neighbours in (None, kernels.l1_topk(keys, kernels.pack(keys), n, k)[1]):
        kernel = LazyKernel(situations, actions, utilities=utilities, neighbours=neighbours)
        for draw in range(3):
            rules = [("random", draw_tie_seeds(torch.Generator().manual_seed(10 * draw + j))) for j in (1, 2)]
            candidates, _, bounds, best = kernel.search(
                queries, K, k, candidate_rule=rules[0], key_rule=rules[1], aggregation="min"
            )
            expected = actions[candidates.gather(1, best[:, None]).squeeze(1).clamp_min(0)]
            chosen = kernel.choose(
                queries, K, k, candidate_rule=rules[0], key_rule=rules[1], aggregation="min", action_table=actions
            )
            assert torch.equal(chosen, expected)


@needs_kernels
def test_lazy_sets_split_over_threads_is_identical():
    situations, queries = sparse_data(500, 32, 400, seed=3)
    weighted = torch.rand(500, 2)
    rules = [("random", (1, 2)), ("random", (3, 4))]
    one = lazy_sets(queries, situations, weighted, 10, 5, candidate_rule=rules[0], key_rule=rules[1], n_threads=1)
    native_parts = lazy_kernel._parts
    try:
        lazy_kernel._parts = lambda work, n_items, n_threads: min(3, n_items)
        split = lazy_sets(queries, situations, weighted, 10, 5, candidate_rule=rules[0], key_rule=rules[1], n_threads=3)
    finally:
        lazy_kernel._parts = native_parts
    assert torch.equal(one[0], split[0]) and torch.equal(one[1], split[1])


@needs_kernels
def test_unique_rows_match_torch_unique():
    generator = torch.Generator().manual_seed(0)
    base = torch.randint(-3, 4, (40, 6), generator=generator).float() / 2
    rows = base[torch.randint(0, 40, (900,), generator=generator)]
    rows[::7, 0] = -0.0 * rows[::7, 0]  # -0 equals +0
    expected = torch.unique(rows, dim=0, return_inverse=True)
    got = kernels.unique_rows_sorted(rows)
    assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])
    assert all(torch.equal(a, b) for a, b in zip(_unique_rows(rows), expected))
    distinct, inverse = kernels.unique_rows(rows)
    assert torch.equal(distinct[inverse], rows) and distinct.shape[0] <= 40 * 2


# --- matchers over the kernel -----------------------------------------------------------------


@needs_kernels
@pytest.mark.parametrize("tie_break", ["random", "index"])
def test_kernel_matchers_pass_the_conformance_checker(tie_break):
    check_matcher(lambda: CdistMatcher(kernel=True, n_threads=1, tie_break=tie_break), device="cpu")
    check_matcher(lambda: AutoMatcher(kernel=True, n_threads=1, tie_break=tie_break), device="cpu")


@needs_kernels
def test_kernel_matcher_uses_the_kernel_and_equals_torch_cdist_up_to_rounding():
    keys, queries = sparse_data(2000, 32, 64, seed=4)
    fast, slow = CdistMatcher(kernel=True, tie_break="index"), CdistMatcher(tie_break="index")
    fast.add(keys)
    slow.add(keys)
    assert fast.uses_kernel and not slow.uses_kernel
    assert isinstance(AutoMatcher(kernel=True), AutoMatcher)
    for k in (1, 10, 700):
        got = fast.search(queries, k)
        check_search_result("kernel", keys, queries, k, *got)
        expected = slow.search(queries, k)
        torch.testing.assert_close(got[0], expected[0], rtol=1e-6, atol=1e-6)


@needs_kernels
def test_auto_matcher_with_kernel_picks_it_on_cpu():
    matcher = AutoMatcher(kernel=True)
    matcher.add(torch.rand(10, 3))
    assert isinstance(matcher.backend, CdistMatcher) and matcher.backend.uses_kernel


def test_kernel_matcher_falls_back_to_torch_cdist(kernels_off):
    matcher = CdistMatcher(kernel=True)
    keys, queries = sparse_data(100, 8, 5, seed=0)
    matcher.add(keys)
    assert not matcher.uses_kernel
    check_search_result("fallback", keys, queries, 7, *matcher.search(queries, 7))


# --- lazy Q -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def team_memory() -> LazyMemory:
    return explore(CMOMMT(1, 5, 10, arena_radius=3.0, seed=1), RandomPolicy(1.0), 120)


def sim_situations(radius: float, n_envs: int = 40, seed: int = 5) -> torch.Tensor:
    return CMOMMT(n_envs, 10, 15, arena_radius=radius, seed=seed).reset().reshape(-1, 32)


@needs_kernels
@pytest.mark.parametrize("radius", [1.5, 3.0, 9.0])
@pytest.mark.parametrize("learner", ["cooperative", "collective"])
def test_compiled_path_equals_the_reference_with_random_ties(team_memory, radius, learner):
    """Same raw search results (canonical order) and the same generators: identical decisions,
    random tie-breaking included, over several calls."""
    dim, set_size = (None, 5) if learner == "cooperative" else (16, 1)
    fused = LazyQPolicy(team_memory, situation_dim=dim, set_size=set_size, seed=3)
    generic = LazyQPolicy(
        team_memory,
        matcher=partial(CdistMatcher, kernel=True),
        backend="torch",
        situation_dim=dim,
        set_size=set_size,
        seed=3,
    )
    queries = sim_situations(radius)[:, : 32 if dim is None else 16]
    for _ in range(3):
        actions_f, bounds_f = fused.decide(queries)
        actions_g, bounds_g = generic.decide(queries)
        assert fused.path == "compiled" and generic.path == "torch"
        assert torch.equal(bounds_f, bounds_g) and torch.equal(actions_f, actions_g)


@needs_kernels
@pytest.mark.parametrize("aggregator", ["mean", "max", "custom"])
@pytest.mark.parametrize("tie_break", ["random", "index"])
def test_kernel_aggregation_equals_the_torch_aggregation(team_memory, aggregator, tie_break):
    """The built-in reductions run in the compiled call; a custom one goes through torch: both
    decide like the generic path (which always aggregates in torch)."""
    from lazyq_torch.aggregators import Aggregator

    reduction = (
        (lambda values, valid: values.masked_fill(~valid, 0.0).sum(-1)) if aggregator == "custom" else aggregator
    )
    matcher = partial(CdistMatcher, kernel=True, tie_break=tie_break)
    fused = LazyQPolicy(team_memory, matcher=matcher, aggregator=Aggregator(reduction), seed=2)
    generic = LazyQPolicy(team_memory, matcher=matcher, aggregator=Aggregator(reduction), backend="torch", seed=2)
    queries = sim_situations(3.0, n_envs=20)
    for _ in range(2):
        actions_f, bounds_f = fused.decide(queries)
        actions_g, bounds_g = generic.decide(queries)
        assert fused.path == "compiled" and (fused.backend.aggregation is None) == (aggregator == "custom")
        assert torch.equal(bounds_f, bounds_g) and torch.equal(actions_f, actions_g)


def test_a_library_that_does_not_build_warns_once_and_falls_back():
    calls = []

    def build():
        calls.append(1)
        raise OSError("no compiler")

    loader = native.BuildOnce(build, "test library unavailable")
    with pytest.warns(RuntimeWarning, match="test library unavailable .no compiler."):
        assert loader.get() is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert loader.get() is None  # remembered: no second build, no second warning
    assert calls == [1] and loader.failure == "no compiler"
    native.BuildOnce.instances.remove(loader)  # a test-only loader: keep it out of the after-fork reset


def test_a_compiler_error_names_the_c_file_and_line(tmp_path, monkeypatch):
    if native._compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("LAZYQ_KERNEL_CACHE", str(tmp_path / "cache"))
    source = tmp_path / "broken.c"
    source.write_text('#include "lazyq_simd.h"\n\nint64_t lq_broken(void) { return undeclared_name; }\n')
    with pytest.raises(RuntimeError, match=re.escape(f"{source}:3:") + ".*undeclared_name"):
        native.compile_library([source], "broken", [native.CSRC])


def test_lazy_kernel_checks_its_inputs():
    situations, queries = sparse_data(50, 8, 4, seed=0)
    with pytest.raises(ValueError, match="weighted_actions"):
        LazyKernel(situations, torch.zeros(49, 2))
    with pytest.raises(ValueError, match="neighbours"):
        LazyKernel(situations, torch.zeros(50, 2), neighbours=torch.full((50, 3), 50))
    kernel = LazyKernel(situations, torch.zeros(50, 2), neighbours=torch.zeros(50, 3, dtype=torch.int64))
    rules = {"candidate_rule": ("index", (0, 0)), "key_rule": ("index", (0, 0))}
    with pytest.raises(ValueError, match="columns"):
        kernel.search(queries, 4, 2, **rules)
    with pytest.raises(ValueError, match="aggregation"):
        kernel.search(queries, 4, 3, aggregation="min", **rules)  # no utilities
    bad = queries.clone()
    bad[1, 3] = float("inf")
    with pytest.raises(ValueError, match="finite"):
        kernel.search(bad, 4, 3, **rules)
    scored = LazyKernel(situations, torch.zeros(50, 2), utilities=torch.zeros(50))
    with pytest.raises(ValueError, match="finite"):
        scored.choose(bad, 4, 3, aggregation="min", action_table=torch.zeros(50, 2), **rules)
    with pytest.raises(ValueError, match="action_table"):
        scored.choose(queries, 4, 3, aggregation="min", action_table=torch.zeros(49, 2), **rules)
    with pytest.raises(ValueError, match="utilities must be finite"):
        LazyKernel(situations, torch.zeros(50, 2), utilities=torch.full((50,), float("nan")))


def test_reference_without_kernels_equals_the_compiled_path_on_exact_data(team_memory, kernels_off):
    """On values whose L1 sums are exact in float32, the torch reference decides like the kernel."""
    memory = team_memory
    exact = LazyMemory(
        situations=(memory.situations * 8).round() / 8,
        actions=(memory.actions * 8).round() / 8,
        next_situations=memory.next_situations,
        utilities=memory.utilities,
    )
    queries = (sim_situations(3.0) * 8).round() / 8
    torch_path = LazyQPolicy(exact, matcher=partial(CdistMatcher, tie_break="index"))
    out_torch = torch_path.decide(queries)
    assert torch_path.path == "torch"
    native.set_enabled(True)
    if not kernels.available():
        pytest.skip("no compiled kernels")
    kernel_path = LazyQPolicy(exact, matcher=partial(CdistMatcher, tie_break="index"))
    out_kernel = kernel_path.decide(queries)
    assert kernel_path.path == "compiled"
    assert torch.equal(out_torch[0], out_kernel[0]) and torch.equal(out_torch[1], out_kernel[1])


# --- counter-based hash -----------------------------------------------------------------------

COUNTERS = [
    (3, (7, 1, 4, 5, torch.arange(100)[:, None], torch.arange(15)[None, :], 0)),
    (5, (1, torch.arange(-5, 20000, 7))),
    (9, (2, 3, torch.arange(4)[:, None, None], torch.arange(3)[None, :, None], torch.arange(2)[None, None, :], 7)),
    (1, (torch.tensor(5), 3)),
    (2, (torch.arange(6).view(2, 3).t(), torch.arange(2)[None, :] * 0 + 2**40 + 3)),
    (4, (1, torch.arange(10, dtype=torch.int32)[:, None], torch.zeros(1, 0, dtype=torch.int64))),
    (-7, (2**33 + 1, -1, torch.arange(6).view(1, 2, 3, 1) - 3, torch.arange(2).view(2, 1, 1, 1))),
]


@needs_kernels
@pytest.mark.parametrize("case", range(len(COUNTERS)))
def test_native_counter_hash_equals_torch(case):
    seed, counters = COUNTERS[case]
    fast_hash, fast_uniform = counter_hash(seed, *counters), counter_uniform(seed, *counters)
    native.set_enabled(False)
    try:
        slow_hash, slow_uniform = counter_hash(seed, *counters), counter_uniform(seed, *counters)
    finally:
        native.set_enabled(True)
    assert fast_hash.dtype == slow_hash.dtype == torch.int64 and torch.equal(fast_hash, slow_hash)
    assert fast_uniform.dtype == slow_uniform.dtype == torch.float32 and torch.equal(fast_uniform, slow_uniform)


# --- simulator --------------------------------------------------------------------------------


def dense_sense(sim: CMOMMT) -> tuple[torch.Tensor, torch.Tensor]:
    """The sensing rings as the simulator first computed them: a bearing for every pair."""

    def ring(offsets, distances, sensed):
        out = torch.zeros(sim.n_envs, sim.n_robots, sim.n_sectors)
        if offsets.shape[2] == 0:
            return out
        bearing = torch.atan2(offsets[..., 1], offsets[..., 0]) - sim.robot_heading[..., None]
        bearing = torch.remainder(bearing, TWO_PI)
        sector = (bearing * (sim.n_sectors / TWO_PI)).floor().long().clamp_(0, sim.n_sectors - 1)
        proximity = 1.0 - distances / sim.sensor_range[None, :, None]
        proximity = torch.where(sensed, proximity, torch.zeros_like(proximity))
        return out.scatter_reduce_(-1, sector, proximity, reduce="amax", include_self=True)

    t_off, t_dist, t_sensed = sim.target_offsets()
    r_off, r_dist, r_sensed = sim.robot_offsets()
    return torch.cat((ring(t_off, t_dist, t_sensed), ring(r_off, r_dist, r_sensed)), dim=-1), t_sensed.any(dim=1)


def dense_move_targets(sim: CMOMMT) -> None:
    """Target motion as first written: atan2 of every mirrored heading."""
    turn = sim._uniform(8, sim._target_ids) < sim.p_turn
    new_heading = wrap_angle(TWO_PI * sim._uniform(9, sim._target_ids))
    heading = torch.where(turn, new_heading, sim.target_heading)
    velocity = sim.target_speed[..., None] * torch.stack((heading.cos(), heading.sin()), dim=-1)
    pos = sim.target_pos + velocity
    radius = sim.arena_radius[:, None]
    norm = torch.linalg.vector_norm(pos, dim=-1)
    outside = norm > radius
    normal = pos / norm.clamp_min(1e-12)[..., None]
    reflected_pos = pos - 2.0 * (norm - radius)[..., None] * normal
    unit = torch.stack((heading.cos(), heading.sin()), dim=-1)
    mirrored = unit - 2.0 * (unit * normal).sum(-1, keepdim=True) * normal
    mirrored_heading = torch.atan2(mirrored[..., 1], mirrored[..., 0])
    pos = torch.where(outside[..., None], reflected_pos, pos)
    sim.target_pos = sim._project_inside(pos)
    sim.target_heading = torch.where(outside, mirrored_heading, heading)


WORLDS = [
    dict(n_envs=1, n_robots=1, n_targets=1),
    dict(n_envs=3, n_robots=4, n_targets=5),
    dict(n_envs=7, n_robots=10, n_targets=15, arena_radius=1.5),
    dict(n_envs=30, n_robots=10, n_targets=15, arena_radius=torch.linspace(1, 9, 30)),
    dict(n_envs=6, n_robots=30, n_targets=15, arena_radius=2.0),
    dict(n_envs=5, n_robots=3, n_targets=0),
    dict(n_envs=4, n_robots=5, n_targets=9, sensor_range=torch.tensor([0.5, 1, 1.5, 2, 3.0]), p_turn=0.5),
]


def trajectory(sim: CMOMMT, steps: int, seed: int) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    records = [sim.reset(seed=seed)]
    for _ in range(steps):
        actions = torch.rand(sim.n_envs, sim.n_robots, 2, generator=generator) * 2.4 - 1.2
        result = sim.step(actions)
        records += [
            result.situations,
            result.observed,
            result.count,
            result.reward,
            sim.robot_pos,
            sim.robot_heading,
            sim.target_pos,
            sim.target_heading,
        ]
    return records


@pytest.mark.parametrize("world", range(len(WORLDS)))
def test_sensing_and_bounces_equal_the_dense_formulas(world, monkeypatch):
    """The compiled sensing (CPU), the compacted torch sensing and the compacted bounce give the
    dense computation's trajectories bit for bit."""
    kwargs = WORLDS[world]
    fast = trajectory(CMOMMT(**kwargs), 40, seed=world)
    compact = CMOMMT(**kwargs)
    monkeypatch.setattr(compact, "_sense", compact._sense_torch)
    compacted = trajectory(compact, 40, seed=world)
    dense = CMOMMT(**kwargs)
    monkeypatch.setattr(dense, "_sense", lambda: dense_sense(dense))
    monkeypatch.setattr(dense, "_move_targets", lambda: dense_move_targets(dense))
    reference = trajectory(dense, 40, seed=world)
    for name, records in (("fast", fast), ("compacted torch", compacted)):
        for i, (got, expected) in enumerate(zip(records, reference)):
            assert got.dtype == expected.dtype and torch.equal(got, expected), f"{name}: record {i}"


@needs_kernels
def test_native_sensing_on_random_states_equals_torch():
    """Many random placements, headings anywhere (wrapping), ranges and sector counts."""
    generator = torch.Generator().manual_seed(0)
    for n_sectors, radius in ((16, 1.2), (7, 3.0), (1, 0.8)):
        sim = CMOMMT(
            64,
            6,
            11,
            arena_radius=radius,
            n_sectors=n_sectors,
            sensor_range=torch.tensor([0.3, 0.7, 1.0, 1.0, 1.6, 2.5]),
        )
        sim.set_state(
            robot_pos=(torch.rand(64, 6, 2, generator=generator) - 0.5) * 2 * radius,
            robot_heading=(torch.rand(64, 6, generator=generator) - 0.5) * 20,
            target_pos=(torch.rand(64, 11, 2, generator=generator) - 0.5) * 2 * radius,
        )
        fast, slow, dense = sim._sense(), sim._sense_torch(), dense_sense(sim)
        assert torch.equal(fast[0], dense[0]) and torch.equal(fast[1], dense[1])
        assert torch.equal(slow[0], dense[0]) and torch.equal(slow[1], dense[1])
    assert math.isclose(float(torch.tensor(TWO_PI, dtype=torch.float32)), 6.2831854820251465)


@needs_kernels
@pytest.mark.parametrize("n_sectors", [16, 7, 1])
def test_native_sensing_on_sector_edges_equals_torch(n_sectors):
    """Bearings on and a few ulps either side of every sector edge (where the kernel's fast
    approximate angle must defer to atan2f), at the wrap, and targets on the robot itself."""
    n_targets = 3 * n_sectors + 2
    sim = CMOMMT(8, 1, n_targets, arena_radius=3.0, n_sectors=n_sectors, sensor_range=2.0)
    headings = torch.tensor([0.0, 0.3, -1.1, 3.1, -3.14159, 2.0, 1e-7, -2.5])
    edges = torch.arange(n_sectors, dtype=torch.float64) * (2 * math.pi / n_sectors)
    angles = []
    for heading in headings.tolist():
        around = torch.cat([edges - 3e-7, edges, edges + 3e-7]) + heading
        angles.append(torch.cat([around, torch.tensor([heading + math.pi, 0.0])]))
    angles = torch.stack(angles)  # (E, M)
    radius = torch.full_like(angles, 0.75)
    radius[:, -1] = 0.0  # a target on the robot: atan2(0, 0)
    target_pos = torch.stack([radius * angles.cos(), radius * angles.sin()], dim=-1).float()
    sim.set_state(robot_pos=torch.zeros(8, 1, 2), robot_heading=headings[:, None], target_pos=target_pos)
    fast, dense = sim._sense(), dense_sense(sim)
    assert torch.equal(fast[0], dense[0]) and torch.equal(fast[1], dense[1])


def test_simulator_without_kernels_is_identical(kernels_off):
    kwargs = WORLDS[3]
    without = trajectory(CMOMMT(**kwargs), 20, seed=1)
    native.set_enabled(True)
    with_kernels = trajectory(CMOMMT(**kwargs), 20, seed=1)
    assert all(torch.equal(a, b) for a, b in zip(without, with_kernels))


# --- sweeps -----------------------------------------------------------------------------------


def test_parallel_sweep_gives_the_serial_rows(tmp_path, monkeypatch, team_memory):
    """sweep_grid on worker processes (largest teams first) returns the serial sweep's rows."""
    import functools
    from hydra import compose, initialize_config_dir

    from lazyq_torch.app import CONFIG_DIR
    from lazyq_torch.experiments.common import Context
    from lazyq_torch.experiments.fig6_8 import sweep_grid
    from lazyq_torch.policies import ACMOMMTPolicy

    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose(config_name="config", overrides=["sim.n_targets=6"])
    ctx = Context(cfg=cfg, out_dir=tmp_path, device=torch.device("cpu"))
    policies = {"lazy": functools.partial(LazyQPolicy, team_memory), "acmommt": ACMOMMTPolicy}
    runs = {}
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for workers in ("1", "2"):
            monkeypatch.setenv("LAZYQ_SWEEP_WORKERS", workers)
            runs[workers] = sweep_grid(ctx, policies, [1, 4, 2], [1.5, 4.0], n_runs=2, n_steps=15)
    finally:
        torch.set_num_threads(previous)
    assert runs["1"] == runs["2"] and len(runs["1"]) == 3 * 2 * 2 * 2
