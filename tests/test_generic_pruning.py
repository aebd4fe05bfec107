"""The generic path's fast parts: rows of a search call, the dense tie selection, pruned ``act``.

* ``Matcher.search(..., seeds=, rows=)`` returns exactly the given rows of the call whose seeds
  they are, for every matcher;
* ``kernels.select_ties`` over a full distance matrix equals ``search_with_ties`` (the torch tie
  rule) on data full of ties, and FAISS flat's dense search equals its torch tie path;
* ``LazyQPolicy.act`` on the generic path (FAISS flat, or kernel matchers with ``fused=False``)
  searches fewer similar sets (:class:`~lazyq_torch.lazy.backends.PessimisticPruning`) and
  chooses what ``decide`` chooses, step after step, on memories where the pruning's every case
  occurs; configurations it cannot prune exactly are declined.
"""

from __future__ import annotations

from functools import partial

import pytest
import torch

from lazyq_torch import native
from lazyq_torch.lazy.rule import bounds_of
from lazyq_torch.matchers import FaissFlatMatcher, FaissIVFMatcher, KernelMatcher, kernels, make_matcher
from lazyq_torch.lazy.backends import PessimisticPruning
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
        expected = search_with_ties(raw_search, torch.arange(n_rows).float()[:, None], width, n_keys,
                                    tie_break=tie_break, generator=g, seeds=seeds, row_ids=rows)
        got = kernels.select_ties(distances.contiguous(), width, tie_break, seeds, rows)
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


# ------------------------------------------------------------------------------ pruned act
@pytest.fixture(scope="module")
def team_memory() -> LazyMemory:
    return explore(CMOMMT(1, 5, 10, arena_radius=3.0, seed=1), RandomPolicy(1.0), 120)


def situations(n_envs: int = 8, seed: int = 5) -> torch.Tensor:
    return CMOMMT(n_envs, 10, 15, arena_radius=3.0, seed=seed).reset()


class CountingFaiss(FaissFlatMatcher):
    """FAISS flat that counts the query rows its searches were asked for."""

    rows_searched = 0

    def search(self, queries, k, generator=None, **kwargs):
        CountingFaiss.rows_searched += len(queries)
        return super().search(queries, k, generator, **kwargs)


@pytest.mark.parametrize("memory_kind", ["team", "dense_positives", "few_positives"])
@pytest.mark.parametrize("set_size", [1, 5])
def test_pruned_act_chooses_what_decide_chooses(memory_kind, set_size, team_memory):
    memory = team_memory
    if memory_kind == "dense_positives":  # many +1 entries: most candidates are not capped at t
        flip = torch.arange(len(memory)) % 5 == 0
        memory = memory._replace(utilities=torch.where(flip, torch.ones_like(memory.utilities), memory.utilities))
    elif memory_kind == "few_positives":  # fewer +1 entries than k: every set is capped at t
        utilities = memory.utilities.clamp(max=0)
        utilities[:2] = 1
        memory = memory._replace(utilities=utilities)
    make = partial(LazyQPolicy, memory, matcher=partial(CountingFaiss, n_threads=1), set_size=set_size, seed=3)
    acting, deciding = make(), make()
    queries = situations().reshape(-1, 32)
    for step in range(4):
        CountingFaiss.rows_searched = 0
        acted = acting.act(queries)
        searched = CountingFaiss.rows_searched
        decided, _ = deciding.decide(queries)
        assert torch.equal(acted, decided), (memory_kind, set_size, step)
        assert acting.backend.pruning is not None
        assert searched < len(queries) * (1 + acting.rule.width)  # fewer similar sets than decide's
        queries = queries.roll(1, dims=0)


def test_pruned_act_with_tied_sets_equals_decide():
    """Half the memory is two entries repeated (the same situation, two actions) with mixed
    utilities, and the robots sense nothing: every similar set is a random draw among the copies
    of its action, so the bounds, and which action wins, depend on the tie keys of each searched
    row (its row number b K + j in decide's call and decide's seeds), in both implementations of
    the pruned act."""
    g = torch.Generator().manual_seed(2)
    memory = toy_memory(2, n=400)
    situations_ = memory.situations.clone()
    actions = memory.actions.clone()
    situations_[:200], actions[:100], actions[100:200] = 0.0, memory.actions[0], memory.actions[1]
    draw = torch.rand(400, generator=g)
    utilities = torch.where(draw < 0.12, 1, torch.where(draw < 0.5, -1, 0)).to(torch.int8)
    memory = LazyMemory(situations=situations_, actions=actions, next_situations=situations_, utilities=utilities)
    queries = torch.cat([torch.zeros(30, 2), torch.rand(10, 2, generator=g)])
    for glue in ("numpy", "torch"):
        make = partial(LazyQPolicy, memory, matcher="faiss_flat", set_size=3, seed=5)
        acting, deciding = make(), make()
        acting._prepare(torch.device("cpu"))
        acting.backend.pruning.on_cpu = glue == "numpy"
        for step in range(3):
            acted = acting.act(queries)
            assert torch.equal(acted, deciding.decide(queries)[0]), (glue, step)
            assert len(set(map(tuple, acted[:30].tolist()))) == 2  # both repeated actions get chosen


def toy_memory(seed: int, n: int = 240, dim: int = 2) -> LazyMemory:
    """Low-dimensional situations, 15% positive and 10% negative entries: keys of other entries
    often lie nearer than a candidate's own, so every case of the pruning's bound occurs."""
    g = torch.Generator().manual_seed(seed)
    situations = torch.rand(n, dim, generator=g)
    actions = torch.stack([torch.rand(n, generator=g) * 2 - 1, torch.rand(n, generator=g)], dim=1)
    draw = torch.rand(n, generator=g)
    utilities = torch.where(draw < 0.15, 1, torch.where(draw < 0.25, -1, 0)).to(torch.int8)
    return LazyMemory(situations=situations, actions=actions, next_situations=situations.roll(1, 0),
                      utilities=utilities)


@pytest.mark.parametrize("glue", ["numpy", "torch"])
@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("set_size", [1, 2, 4])
def test_pruned_act_on_toy_memories(seed, set_size, glue):
    """Both implementations of the pruned act: numpy bookkeeping (CPU) and torch (any device,
    forced here on CPU)."""
    memory = toy_memory(seed)
    make = partial(LazyQPolicy, memory, matcher="faiss_flat", set_size=set_size, action_weight=0.5, seed=seed)
    acting, deciding = make(), make()
    acting._prepare(torch.device("cpu"))
    assert acting.backend.pruning is not None and acting.backend.pruning.on_cpu
    acting.backend.pruning.on_cpu = glue == "numpy"
    queries = torch.rand(64, 2, generator=torch.Generator().manual_seed(100 + seed))
    for step in range(3):
        assert torch.equal(acting.act(queries), deciding.decide(queries)[0]), (seed, set_size, step)
        queries = queries.flip(0)


@pytest.mark.parametrize("action_weight", [0.5, 2.0])
@pytest.mark.parametrize("set_size", [1, 2, 4])
def test_pruning_upper_bounds_are_sound_and_cap_most_candidates(set_size, action_weight):
    """Every candidate's true bound (decide's) is at most its upper bound, over memories where
    other entries' keys often lie nearer than a candidate's own; most candidates get the cap t."""
    violations = capped = total = 0
    for seed in range(10):
        policy = LazyQPolicy(toy_memory(seed), matcher="faiss_flat", set_size=set_size,
                             action_weight=action_weight, seed=seed)
        queries = torch.rand(64, 2, generator=torch.Generator().manual_seed(seed))
        policy.act(queries)
        stages, pruning = policy.backend, policy.backend.pruning
        sets = stages.sets(queries)
        true_bounds = bounds_of(stages.values, sets, stages.rule.aggregator)
        upper = pruning.upper_bounds(queries, sets.candidates, action_weight * sets.actions, sets.valid)
        # the numpy bounds of act_on_cpu (the own distances: the situation search's)
        own_distance = (queries[:, None, :] - stages.memory.situations[sets.candidates]).abs().sum(-1)
        weighted = (action_weight * stages.memory.actions)[sets.candidates].numpy()
        upper_np = torch.from_numpy(pruning._upper_bounds_np(queries, own_distance.numpy(), sets.candidates.numpy(),
                                                             weighted, sets.valid.numpy()))
        assert torch.equal(upper_np, upper.double())  # the same caps, away from the margin's edge
        violations += int((true_bounds > upper).sum())
        capped += int((upper == pruning.threshold).sum())
        total += upper.numel()
    assert violations == 0
    assert capped > total / 2


@needs_kernels
def test_pruned_act_over_kernel_matchers_equals_the_compiled_choice(team_memory):
    """The generic path over kernel matchers (pruned act) and the compiled path (its own pruning)
    choose the same actions, step after step."""
    generic = LazyQPolicy(team_memory, matcher=partial(KernelMatcher), fused=False, seed=3)
    compiled = LazyQPolicy(team_memory, seed=3)
    for step in range(4):
        queries = situations(seed=step).reshape(-1, 32)
        assert torch.equal(generic.act(queries), compiled.act(queries)), step
    assert generic.path == "torch, generic" and generic.backend.pruning is not None
    assert compiled.path == "compiled"


@pytest.mark.parametrize("kwargs", [dict(aggregator="mean"), dict(aggregator="max"), dict(secondary="mean"),
                                    dict(candidates="grid")])
def test_pruning_is_declined_where_it_would_not_be_exact(kwargs, team_memory):
    policy = LazyQPolicy(team_memory, matcher="faiss_flat", seed=0, **kwargs)
    queries = situations(2).reshape(-1, 32)
    assert torch.equal(policy.act(queries), LazyQPolicy(team_memory, matcher="faiss_flat", seed=0,
                                                        **kwargs).decide(queries)[0])
    assert policy.backend.pruning is None


def test_pruning_is_declined_for_approximate_matchers(team_memory):
    policy = LazyQPolicy(team_memory, matcher="faiss_ivf", seed=0)
    policy.act(situations(1).reshape(-1, 32))
    assert policy.backend.pruning is None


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
    make = partial(LazyQPolicy, memory, candidates=candidates, grid_rotations=9, grid_forwards=3,
                   set_size=set_size, seed=1)
    acting, deciding = make(), make()
    with native.torch_threads(1):  # one part: act takes the pruned choice (as in the app, n_threads: 1)
        for step in range(3):
            queries = situations(30, seed=20 + step).reshape(-1, 32)
            assert torch.equal(acting.act(queries), deciding.decide(queries)[0]), (candidates, positive_share, step)
        assert acting.path == "compiled" and acting.backend.chooses_in_one_call(len(queries))


FEW_ROBOT_MATCHERS = {
    "faiss_flat": "faiss_flat",
    "kernel": "kernel",
    "cdist": "cdist",
    # one probed list of ~6 entries: padded candidates (K = 10) and padded similar sets
    "ivf_one_probe": partial(FaissIVFMatcher, nlist=100, nprobe=1, min_points_per_list=1),
}


@pytest.mark.parametrize("matcher", sorted(FEW_ROBOT_MATCHERS))
@pytest.mark.parametrize("aggregator", ["min", "max"])
def test_act_of_a_few_robots_equals_decide(matcher, aggregator, team_memory):
    """One robot or a few (B K <= 64) on the generic path: ``act`` searches every similar set in
    one call with numpy glue between the two searches; the actions, and both matchers'
    generators, are ``decide``'s, with ties (robots sensing nothing) and, from an approximate
    matcher, padded candidates and padded similar sets."""
    make = partial(LazyQPolicy, team_memory, matcher=FEW_ROBOT_MATCHERS[matcher], aggregator=aggregator, seed=4,
                   fused=False, action_weight=0.5)
    acting, deciding, inspecting = make(), make(), make()
    queries = situations(2, seed=8).reshape(-1, 32)
    queries[::3] = 0.0  # sensing nothing: the zero situation, tied with many entries
    assert torch.equal(acting.act(queries[:1]), deciding.decide(queries[:1])[0])
    inspecting.decide(queries[:1])  # (its backend is made on first use)
    assert acting.backend._few is not None and acting.path == "torch, generic"
    padded = False
    for step, batch in enumerate([1, 2, 6, 1, 3, 5, 1]):
        robots = queries[step:step + batch]
        assert torch.equal(acting.act(robots), deciding.decide(robots)[0]), (step, batch)
        for mine, theirs in ((acting.backend.situation_matcher, deciding.backend.situation_matcher),
                             (acting.backend.key_matcher, deciding.backend.key_matcher)):
            assert torch.equal(mine.generator.get_state(), theirs.generator.get_state())
        sets = inspecting.backend.sets(robots)
        padded |= bool((sets.candidates < 0).any()) and bool((sets.similar < 0).any())
    assert padded == (matcher == "ivf_one_probe")


class HalfFoundFaiss(FaissFlatMatcher):
    """FAISS flat as an approximate index that found only half of each odd row (the rest padded
    with +inf / -1): padded candidates and padded similar sets in every call."""

    @property
    def capabilities(self) -> MatcherCapabilities:
        return MatcherCapabilities(exact=False, metric="l1", engine="faiss", device="cpu")

    def search(self, queries, k, generator=None, **kwargs):
        distances, indices = super().search(queries, k, generator, **kwargs)
        odd = torch.arange(indices.shape[0]) % 2 == 1
        distances[odd, max(1, k // 2):] = float("inf")
        indices[odd, max(1, k // 2):] = -1
        return distances, indices


@pytest.mark.parametrize("aggregator", ["min", "max"])
def test_act_of_a_few_robots_ignores_padding_as_decide(aggregator, team_memory):
    """Padded candidates never win and padded set entries never count, in ``act`` as in
    ``decide``: entry 0 (what a padded index points at) is made the extreme value."""
    utilities = team_memory.utilities.clone()
    utilities[0] = -1 if aggregator == "min" else 1
    memory = team_memory._replace(utilities=utilities)
    # and a memory where entry 0's action (what a padded candidate proposes) has the only good
    # sets: with a large action weight a set holds entries of the candidate's own action
    lured = torch.arange(600) >= 590
    actions = torch.where(lured[:, None], team_memory.actions[0], team_memory.actions)
    lure = team_memory._replace(actions=actions, utilities=torch.where(lured | (torch.arange(600) == 0), 1, -1).to(torch.int8))
    queries = situations(1, seed=3).reshape(-1, 32)
    for memory, weight in ((memory, 1.0), (lure, 100.0)):
        make = partial(LazyQPolicy, memory, matcher=HalfFoundFaiss, aggregator=aggregator, seed=1, action_weight=weight)
        acting, deciding = make(), make()
        for batch in (1, 2, 5, 6, 2):
            assert torch.equal(acting.act(queries[:batch]), deciding.decide(queries[:batch])[0]), batch
        assert acting.backend._few is not None


@pytest.mark.parametrize("seed", range(3))
def test_a_few_robots_among_many_entries_are_pruned_as_decide(seed, monkeypatch):
    """From FEW_ROWS_WORK key components on (one robot at N = 10k), even a call of at most 64
    similar sets takes the pruned act (here forced on toy memories): decide's actions."""
    monkeypatch.setattr(PessimisticPruning, "FEW_ROWS_WORK", 0)
    memory = toy_memory(seed)
    make = partial(LazyQPolicy, memory, matcher="faiss_flat", set_size=2, action_weight=0.5, seed=seed)
    acting, deciding = make(), make()
    calls = []
    acting._prepare(torch.device("cpu"))
    original = acting.backend.pruning.act_on_cpu
    monkeypatch.setattr(acting.backend.pruning, "act_on_cpu", lambda *args: calls.append(1) or original(*args))
    queries = torch.rand(6, 2, generator=torch.Generator().manual_seed(seed))
    for batch in (1, 2, 6, 1):
        assert torch.equal(acting.act(queries[:batch]), deciding.decide(queries[:batch])[0]), batch
    assert len(calls) == 4


def test_act_of_a_few_robots_refuses_what_decide_refuses(team_memory):
    policy = LazyQPolicy(team_memory, matcher="faiss_flat", seed=0)
    with pytest.raises(ValueError, match="finite"):
        policy.act(torch.full((1, 32), float("nan")))
    with pytest.raises(ValueError, match="shape"):
        policy.act(torch.zeros(1, 31))


@pytest.mark.parametrize("matcher", ["faiss_flat", "ivf_one_probe", "kernel"])
def test_act_of_one_robot_equals_decide(matcher, team_memory):
    """One robot's situation on CPU ((D,), (1, D), (1, 1, D)) takes ``TorchStages.act_one``:
    ``decide``'s action, both generators as after ``decide``, a fresh tensor (not a view of the
    memory), and a non-finite situation refused with ``act``'s message, nothing drawn (FAISS
    flat's own refusal)."""
    make = partial(LazyQPolicy, team_memory, matcher=FEW_ROBOT_MATCHERS[matcher], seed=2, fused=False)
    acting, deciding = make(), make()
    queries = situations(2, seed=4).reshape(-1, 32)
    queries[::4] = 0.0  # ties
    deciding.decide(queries[:1])
    acting.act(queries[:1])
    assert acting._one_dim == 32 and acting.backend.acts_on_one

    def generators(policy):
        return [m.generator.get_state() for m in (policy.backend.situation_matcher, policy.backend.key_matcher)]

    for step in range(1, 12):
        situation = queries[step:step + 1]
        shape = [(1, 32), (32,), (1, 1, 32)][step % 3]
        action = acting.act(situation.reshape(shape))
        assert action.shape == shape[:-1] + (2,)
        assert torch.equal(action.reshape(1, 2), deciding.decide(situation)[0]), step
        assert all(torch.equal(a, b) for a, b in zip(generators(acting), generators(deciding)))
    before = acting.memory.actions.clone()
    acting.act(queries[1:2]).add_(100.0)
    assert torch.equal(acting.memory.actions, before)
    states = generators(acting)
    for bad in (float("nan"), float("inf"), -float("inf")):
        situation = queries[3:4].clone()
        situation[0, 7] = bad
        with pytest.raises(ValueError, match=r"^situations must be finite \(got NaN or inf\)$") as caught:
            acting.act(situation)
        assert caught.value.__context__ is None
        assert all(torch.equal(a, b) for a, b in zip(generators(acting), states))
