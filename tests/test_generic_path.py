"""The torch reference and the compiled engine's pruned choice, through ``act`` and ``decide``.

* ``Matcher.search(..., seeds=, rows=)`` returns exactly the given rows of the call whose seeds
  they are, for every matcher;
* ``kernel_ties.select_ties`` over a full distance matrix equals ``search_with_ties`` (the torch tie
  rule) on data full of ties, and FAISS flat's dense search equals its torch tie path;
* ``LazyQPolicy.act`` on the torch reference (FAISS, IVF, or kernel matchers with
  ``backend="torch"``) is ``decide``'s choice for one robot and for many, with padded
  candidates and padded similar sets; the compiled engine's pruned ``act`` is its full decision.
"""

from __future__ import annotations

from functools import partial

import pytest
import torch

from lazyq_torch import native
from lazyq_torch.matchers import FaissFlatMatcher, FaissIVFMatcher, KernelMatcher, kernel_ties, kernels, make_matcher
from lazyq_torch.matchers.base import MatcherCapabilities
from lazyq_torch.matchers.ties import draw_tie_seeds, search_with_ties
from lazyq_torch.memory import LazyMemory, explore
from lazyq_torch.policies import LazyQPolicy, RandomPolicy
from lazyq_torch.sim import CMOMMT

needs_kernels = pytest.mark.skipif(not kernels.available(), reason="compiled kernels unavailable")


def tied_keys(n: int, d: int, seed: int) -> torch.Tensor:
    """Keys on a coarse grid with many exact duplicates (ties at every distance)."""
    g = torch.Generator().manual_seed(seed)
    keys = torch.randint(0, 3, (n, d), generator=g).float() * 0.5
    keys[: n // 3] = 0.0  # a block of identical keys, like the "nothing sensed" situations
    return keys


@pytest.mark.parametrize("name", ["cdist", "kernel", "faiss_flat", "faiss_ivf", "kernel_ivf", "auto"])
@pytest.mark.parametrize("tie_break", ["random", "index"])
def test_rows_of_a_call_equal_that_call(name, tie_break):
    keys = tied_keys(300, 6, seed=1)
    queries = torch.cat([keys[:40] + 0.0, tied_keys(40, 6, seed=2)])
    matcher = make_matcher(name, tie_break=tie_break, seed=4)
    matcher.add(keys)
    k = 7
    full = matcher.search(queries, k, generator=torch.Generator().manual_seed(9))
    seeds = draw_tie_seeds(torch.Generator().manual_seed(9)) if tie_break == "random" else None
    rows = torch.tensor([3, 0, 41, 79, 12, 12, 55])
    state = matcher.generator.get_state()
    part = matcher.search(queries[rows], k, seeds=seeds, rows=rows)
    assert torch.equal(matcher.generator.get_state(), state)  # given seeds: nothing drawn
    assert torch.equal(part[0], full[0][rows]) and torch.equal(part[1], full[1][rows])


def test_rows_must_match_the_queries():
    matcher = make_matcher("faiss_flat")
    matcher.add(tied_keys(20, 3, seed=0))
    with pytest.raises(ValueError, match="rows must be a \\(2,\\) tensor"):
        matcher.search(torch.zeros(2, 3), 2, seeds=(1, 2), rows=torch.arange(3))


@needs_kernels
@pytest.mark.parametrize("tie_break", ["random", "index"])
def test_select_ties_equals_the_torch_tie_rule(tie_break):
    g = torch.Generator().manual_seed(0)
    for trial in range(120):
        n_rows = int(torch.randint(1, 12, (1,), generator=g))
        n_keys = int(torch.randint(1, 400, (1,), generator=g))
        width = int(torch.randint(1, 70, (1,), generator=g))  # also wider than n_keys: padding
        levels = int(torch.randint(1, 5, (1,), generator=g))
        if trial % 4 == 0:
            distances = torch.rand(n_rows, n_keys, generator=g)
        else:
            distances = torch.randint(0, levels, (n_rows, n_keys), generator=g).float() * 0.25

        def raw_search(queries, w):
            return torch.topk(distances[queries[:, 0].long()], w, dim=1, largest=False, sorted=True)

        seeds = tuple(int(x) for x in torch.randint(0, 2**32, (2,), generator=g))
        rows = torch.randint(0, 2**40, (n_rows,), generator=g)
        expected = search_with_ties(
            raw_search,
            torch.arange(n_rows).float()[:, None],
            width,
            n_keys,
            tie_break=tie_break,
            generator=g,
            seeds=seeds,
            row_ids=rows,
        )
        got = kernel_ties.select_ties(distances.contiguous(), width, tie_break, seeds, rows)
        assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1]), (trial, n_rows, n_keys, width)


@needs_kernels
@pytest.mark.parametrize("tie_break", ["random", "index"])
def test_faiss_flat_dense_search_equals_its_torch_tie_path(tie_break):
    keys = tied_keys(500, 8, seed=3)
    queries = torch.cat([torch.zeros(5, 8), tied_keys(30, 8, seed=4), torch.rand(10, 8)])
    results = []
    for enabled in (True, False):
        native.set_enabled(enabled)
        try:
            matcher = FaissFlatMatcher(n_threads=1, tie_break=tie_break, seed=2)
            matcher.add(keys)
            results.append([matcher.search(queries, k) for k in (1, 6, 64, 700)])
        finally:
            native.set_enabled(True)
    for (d1, i1), (d2, i2) in zip(*results):
        assert torch.equal(d1, d2) and torch.equal(i1, i2)


# ------------------------------------------------------------------------------ act == decide
@pytest.fixture(scope="module")
def team_memory() -> LazyMemory:
    return explore(CMOMMT(1, 5, 10, arena_radius=3.0, seed=1), RandomPolicy(1.0), 120)


def situations(n_envs: int = 8, seed: int = 5) -> torch.Tensor:
    return CMOMMT(n_envs, 10, 15, arena_radius=3.0, seed=seed).reset()


@needs_kernels
def test_the_reference_over_kernel_matchers_equals_the_compiled_choice(team_memory):
    """The torch reference over kernel matchers and the compiled engine (its pruned choice)
    choose the same actions, step after step."""
    reference = LazyQPolicy(team_memory, matcher=partial(KernelMatcher), backend="torch", seed=3)
    compiled = LazyQPolicy(team_memory, seed=3)
    for step in range(4):
        queries = situations(seed=step).reshape(-1, 32)
        assert torch.equal(reference.act(queries), compiled.act(queries)), step
    assert reference.path == "torch" and compiled.path == "compiled"


@pytest.mark.skipif(not kernels.available(), reason="compiled kernels unavailable")
@pytest.mark.parametrize("candidates", ["memory", "grid"])
@pytest.mark.parametrize("positive_share, set_size", [(0.06, 5), (0.14, 1), (0.14, 2)])
def test_compiled_pruned_choice_equals_the_full_decision(candidates, positive_share, set_size):
    """The compiled act (pruned, with each utility level's nearest members by situation distance
    and, past them, the full scan) chooses what the compiled decide (every set scanned) chooses,
    with more than the 64 members the near lists hold; with k = 1 and ~20% positive entries many
    candidates could beat a bound of 0, so a wrong refutation changes choices."""
    memory = explore(CMOMMT(1, 5, 10, arena_radius=3.0, seed=2), RandomPolicy(1.0), 400)  # 2,000 entries
    g = torch.Generator().manual_seed(7)
    flip = torch.rand(len(memory), generator=g) < positive_share
    memory = memory._replace(utilities=torch.where(flip, torch.ones_like(memory.utilities), memory.utilities))
    make = partial(
        LazyQPolicy, memory, candidates=candidates, grid_rotations=9, grid_forwards=3, set_size=set_size, seed=1
    )
    acting, deciding = make(), make()
    with native.torch_threads(1):  # one part: act takes the pruned choice (as in the app, n_threads: 1)
        for step in range(3):
            queries = situations(30, seed=20 + step).reshape(-1, 32)
            assert torch.equal(acting.act(queries), deciding.decide(queries)[0]), (candidates, positive_share, step)
        assert acting.path == "compiled" and acting.backend.chooses_in_one_call(len(queries))


REFERENCE_MATCHERS = {
    "faiss_flat": "faiss_flat",
    "kernel": "kernel",
    "cdist": "cdist",
    # one probed list of ~6 entries: padded candidates (K = 10) and padded similar sets
    "ivf_one_probe": partial(FaissIVFMatcher, nlist=100, nprobe=1, min_points_per_list=1),
}


def generators(policy):
    return [m.generator.get_state() for m in (policy.backend.situation_matcher, policy.backend.key_matcher)]


@pytest.mark.parametrize("matcher", sorted(REFERENCE_MATCHERS))
@pytest.mark.parametrize("aggregator", ["min", "max"])
def test_reference_act_equals_decide_for_one_robot_and_many(matcher, aggregator, team_memory):
    """``act`` on the torch reference, batch after batch (one robot in every shape, a few, many):
    ``decide``'s actions and both matchers' generators as after ``decide``, with ties (robots
    sensing nothing) and, from an approximate matcher, padded candidates and padded similar sets."""
    make = partial(
        LazyQPolicy,
        team_memory,
        matcher=REFERENCE_MATCHERS[matcher],
        aggregator=aggregator,
        seed=4,
        backend="torch",
        action_weight=0.5,
    )
    acting, deciding, inspecting = make(), make(), make()
    queries = situations(8, seed=8).reshape(-1, 32)
    queries[::3] = 0.0  # sensing nothing: the zero situation, tied with many entries
    inspecting.decide(queries[:1])  # (its backend is made on first use)
    padded = False
    for step, batch in enumerate([1, 2, 6, 1, 3, 5, 1, 40]):
        robots = queries[step : step + batch]
        shape = [(batch, 32), (1, batch, 32)][step % 2] if batch > 1 else [(1, 32), (32,), (1, 1, 32)][step % 3]
        action = acting.act(robots.reshape(shape))
        assert action.shape == shape[:-1] + (2,)
        assert torch.equal(action.reshape(batch, 2), deciding.decide(robots)[0]), (step, batch)
        assert all(torch.equal(a, b) for a, b in zip(generators(acting), generators(deciding)))
        sets = inspecting.backend.sets(robots)
        padded |= bool((sets.candidates < 0).any()) and bool((sets.similar < 0).any())
    assert acting.path == "torch"
    assert padded == (matcher == "ivf_one_probe")
    before = acting.memory.actions.clone()
    acting.act(queries[1:2]).add_(100.0)  # a fresh tensor, not a view of the memory
    assert torch.equal(acting.memory.actions, before)


class HalfFoundFaiss(FaissFlatMatcher):
    """FAISS flat as an approximate index that found only half of each odd row (the rest padded
    with +inf / -1): padded candidates and padded similar sets in every call."""

    @property
    def capabilities(self) -> MatcherCapabilities:
        return MatcherCapabilities(exact=False, metric="l1", engine="faiss", device="cpu")

    def search(self, queries, k, generator=None, **kwargs):
        distances, indices = super().search(queries, k, generator, **kwargs)
        odd = torch.arange(indices.shape[0]) % 2 == 1
        distances[odd, max(1, k // 2) :] = float("inf")
        indices[odd, max(1, k // 2) :] = -1
        return distances, indices


@pytest.mark.parametrize("aggregator", ["min", "max"])
def test_padding_never_wins_and_never_counts(aggregator, team_memory):
    """Padded candidates never win and padded set entries never count, in ``act`` as in
    ``decide``: entry 0 (what a padded index points at) is made the extreme value, and in a
    second memory entry 0's action has the only good sets."""
    utilities = team_memory.utilities.clone()
    utilities[0] = -1 if aggregator == "min" else 1
    memory = team_memory._replace(utilities=utilities)
    lured = torch.arange(600) >= 590
    actions = torch.where(lured[:, None], team_memory.actions[0], team_memory.actions)
    lure = team_memory._replace(
        actions=actions, utilities=torch.where(lured | (torch.arange(600) == 0), 1, -1).to(torch.int8)
    )
    queries = situations(1, seed=3).reshape(-1, 32)
    for memory, weight in ((memory, 1.0), (lure, 100.0)):
        make = partial(LazyQPolicy, memory, matcher=HalfFoundFaiss, aggregator=aggregator, seed=1, action_weight=weight)
        acting, deciding = make(), make()
        for batch in (1, 2, 5, 6, 2):
            assert torch.equal(acting.act(queries[:batch]), deciding.decide(queries[:batch])[0]), batch
        chosen = acting.act(queries)
        sets = acting.backend.sets(queries)
        winners = sets.candidates[(sets.actions == chosen[:, None, :]).all(-1)]
        assert bool((winners >= 0).any())


@pytest.mark.parametrize("matcher", ["faiss_flat", "kernel", "cdist"])
def test_act_refuses_what_decide_refuses_and_draws_nothing(matcher, team_memory):
    policy = LazyQPolicy(team_memory, matcher=matcher, seed=0)
    queries = situations(1, seed=3).reshape(-1, 32)
    policy.act(queries[:1])
    states = generators(policy)
    for bad in (float("nan"), float("inf"), -float("inf")):
        for batch in (1, 3):
            situation = queries[:batch].clone()
            situation[0, 7] = bad
            with pytest.raises(ValueError, match=r"^situations must be finite \(got NaN or inf\)$"):
                policy.act(situation)
            assert all(torch.equal(a, b) for a, b in zip(generators(policy), states))
    with pytest.raises(ValueError, match="shape"):
        policy.act(torch.zeros(1, 31))
