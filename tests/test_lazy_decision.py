"""One lazy-Q decision: every policy config of conf/policy/ on every path, through every entry point.

* ``act`` and ``decide`` choose the same actions for every config, kernels on and off
  (``check_policy``, which also checks shapes, flat batches, NaN and the dimension);
* the compiled path equals the generic path over kernel matchers (the reference: two plain L1
  searches with the matchers' tie rules, torch scoring) bit for bit, through ``decide``, ``act``
  and the app's loop (``rollout``);
* the torch fused path equals the compiled one on data whose L1 sums are exact in float32;
* the path is chosen by the matchers' capabilities, not their class.
"""

from __future__ import annotations

import functools
from functools import partial
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from lazyq_torch.aggregators import Aggregator, masked_min
from lazyq_torch.app import CONFIG_DIR
from lazyq_torch.experiments.runner import rollout
from lazyq_torch import native
from lazyq_torch.lazy import kernel as decision_kernel
from lazyq_torch.matchers import KernelMatcher, Matcher, MatcherCapabilities, kernels, make_matcher
from lazyq_torch.memory import LazyMemory, explore
from lazyq_torch.policies import LazyQPolicy, RandomPolicy
from lazyq_torch.sim import CMOMMT
from lazyq_torch.testing import check_policy

POLICY_CONFIGS = sorted(p.stem for p in (Path(CONFIG_DIR) / "policy").glob("*.yaml"))
LAZY_CONFIGS = [name for name in POLICY_CONFIGS if name.startswith("lazy_")]


def compiled_available() -> bool:
    return kernels.available() and decision_kernel.available()


needs_kernels = pytest.mark.skipif(not compiled_available(), reason="compiled kernels unavailable")


@functools.lru_cache(maxsize=None)
def policy_node(name: str, *overrides: str):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=[f"policy={name}", *overrides]).policy


@pytest.fixture(scope="module")
def team_memory() -> LazyMemory:
    """A small team memory with counts and sector metadata (every variant can use it)."""
    return explore(CMOMMT(1, 5, 10, arena_radius=3.0, seed=1), RandomPolicy(1.0), 80)


def exact(memory: LazyMemory) -> LazyMemory:
    """The memory on a grid of 1/8: every L1 sum of its situations and actions is exact in float32."""
    return memory._replace(
        situations=(memory.situations * 8).round() / 8,
        actions=(memory.actions * 8).round() / 8,
        next_situations=(memory.next_situations * 8).round() / 8,
    )


def lazy(name: str, memory: LazyMemory, matcher=None, **kwargs) -> LazyQPolicy:
    build = instantiate(policy_node(name), _partial_=True)
    matcher = instantiate(_matcher_node("cdist")) if matcher is None else matcher
    if "aggregator" not in policy_node(name):  # the job's aggregator group (min), as the experiments give it
        kwargs.setdefault("aggregator", Aggregator("min"))
    return build(memory=memory, matcher=matcher, seed=3, **kwargs)


@functools.lru_cache(maxsize=None)
def _matcher_node(name: str):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=[f"matcher={name}"]).matcher


def situations_of(n_envs: int = 6, radius: float = 2.5, seed: int = 5) -> torch.Tensor:
    return CMOMMT(n_envs, 5, 8, arena_radius=radius, seed=seed).reset()


# ------------------------------------------------------------------------------ act == decide
@pytest.mark.parametrize("kernels", ["on", "off"])
@pytest.mark.parametrize("name", LAZY_CONFIGS)
def test_every_lazy_config_acts_as_it_decides(name, kernels, team_memory):
    native.set_enabled(kernels == "on")
    try:
        check_policy(lambda: lazy(name, team_memory), situations_of())
        policy = lazy(name, team_memory)
        policy.act(situations_of(1))
        if kernels == "off":
            assert policy.path == "torch"
        elif compiled_available():
            assert policy.path == "compiled"
    finally:
        native.set_enabled(True)


@pytest.mark.parametrize("name", [n for n in POLICY_CONFIGS if not n.startswith("lazy_")])
def test_every_hand_written_config_passes_check_policy(name):
    sim = CMOMMT(4, 6, 8, arena_radius=2.5, seed=2)
    situations = sim.reset()
    check_policy(lambda: instantiate(policy_node(name)), situations, sim=sim)


@pytest.mark.parametrize("matcher", ["cdist", "kernel", "auto", "faiss_flat", "faiss_ivf", "kernel_ivf"])
def test_every_matcher_config_acts_as_it_decides(matcher, team_memory):
    check_policy(lambda: lazy("lazy_q", team_memory, matcher=instantiate(_matcher_node(matcher))), situations_of())


# ------------------------------------------------------------------------------ compiled == reference
@needs_kernels
@pytest.mark.parametrize("name", LAZY_CONFIGS)
def test_compiled_path_equals_the_reference_over_kernel_matchers(name, team_memory):
    """The reference: the matchers' own searches (kernel sums, their tie rules), torch scoring."""
    compiled = lazy(name, team_memory)
    reference = lazy(name, team_memory, matcher=partial(KernelMatcher), backend="torch")
    queries = situations_of(8).reshape(-1, 32)
    for _ in range(3):
        actions_c, bounds_c = compiled.decide(queries)
        actions_r, bounds_r = reference.decide(queries)
        assert reference.path == "torch"
        assert compiled.path == "compiled"
        assert torch.equal(compiled.values, reference.values)
        assert torch.equal(bounds_c, bounds_r) and torch.equal(actions_c, actions_r)


@needs_kernels
@pytest.mark.parametrize("name", LAZY_CONFIGS)
def test_the_app_loop_is_the_same_on_every_path(name, team_memory):
    """rollout (the experiments' loop: act every step) of the compiled policy and of the
    reference give the same episode, step for step."""
    runs = []
    for matcher, backend in ((None, "auto"), (partial(KernelMatcher), "torch")):
        policy = lazy(name, team_memory, matcher=matcher, backend=backend)
        runs.append(rollout(CMOMMT(3, 5, 8, arena_radius=2.5, seed=4), policy, 15, record_trajectories=True))
    assert torch.equal(runs[0].count, runs[1].count)
    assert torch.equal(runs[0].robot_pos, runs[1].robot_pos)


@needs_kernels
@pytest.mark.parametrize("name", [n for n in LAZY_CONFIGS if "smooth" not in n])
def test_torch_path_equals_the_compiled_path_on_exact_data(name, team_memory):
    """Kernels off (torch.cdist sums in another order) and on give the same decisions where every
    sum is exact (the ring blur's weights are not dyadic: its configs are checked above)."""
    memory = exact(team_memory)
    queries = (situations_of(8).reshape(-1, 32) * 8).round() / 8
    native.set_enabled(False)
    try:
        torch_path = lazy(name, memory)
        out_torch = torch_path.decide(queries)
        assert torch_path.path == "torch"
    finally:
        native.set_enabled(True)
    compiled = lazy(name, memory)
    out_compiled = compiled.decide(queries)
    assert torch.equal(out_torch[0], out_compiled[0]) and torch.equal(out_torch[1], out_compiled[1])


# ------------------------------------------------------------------------------ variants run what they say
@pytest.mark.parametrize("kernels", ["on", "off"])
def test_the_grid_variant_acts_on_its_grid(kernels, team_memory):
    from lazyq_torch.policies.lazy_variants import action_grid

    native.set_enabled(kernels == "on")
    try:
        policy = lazy("lazy_grid", team_memory)
        actions = policy.act(situations_of()).reshape(-1, 2)
    finally:
        native.set_enabled(True)
    grid = action_grid(9, 3)
    assert (actions[:, None, :] == grid[None]).all(-1).any(-1).all()


@pytest.mark.parametrize("name", [n for n in LAZY_CONFIGS if n != "lazy_q"])
def test_every_variant_decides_differently_from_the_papers_rule(name, team_memory):
    """A variant config is not silently the paper's rule: over many situations some decision or
    bound differs (values, candidates, order or transform changed)."""
    queries = situations_of(20, radius=2.0).reshape(-1, 32)
    variant = lazy(name, team_memory).decide(queries)
    paper = lazy("lazy_q", team_memory).decide(queries)
    assert not (torch.equal(variant[0], paper[0]) and torch.equal(variant[1], paper[1]))


# ------------------------------------------------------------------------------ path by capability
class WrappedKernel(Matcher):
    """A user's matcher around the kernel matcher, declaring itself exact L1 and delegable."""

    def __init__(self, *, seed: int = 0, declare: bool = True) -> None:
        super().__init__(seed=seed)
        self.inner, self.declare = KernelMatcher(seed=seed), declare

    @property
    def capabilities(self) -> MatcherCapabilities:
        if self.declare:
            return MatcherCapabilities(exact=True, metric="l1", engine="kernel", device="cpu", delegate=True)
        return super().capabilities

    def _add(self, keys):
        self.inner.add(keys)

    def _search_raw(self, queries, k):
        return self.inner._search_raw(queries, k)

    def _reset(self):
        self.inner.reset()


@pytest.mark.parametrize(
    ("matcher", "path"),
    [
        ("cdist", "compiled"),
        ("kernel", "compiled"),
        ("auto", "compiled"),
        ("faiss_flat", "torch"),
        ("faiss_ivf", "torch"),
        ("kernel_ivf", "torch"),
        (partial(WrappedKernel, declare=True), "compiled"),
        (partial(WrappedKernel, declare=False), "torch"),
        (partial(make_matcher, "cdist", p=2.0), "torch"),
    ],
)
def test_the_path_follows_the_matchers_capabilities(matcher, path, team_memory):
    policy = LazyQPolicy(team_memory, matcher=matcher, seed=1)
    policy.act(situations_of(1))
    expected = path if compiled_available() or path != "compiled" else "torch"
    assert policy.path == expected


def test_auto_picks_the_kernel_on_cpu():
    matcher = make_matcher("auto")
    matcher.add(torch.rand(20, 4))
    caps = matcher.capabilities
    assert caps.exact and caps.metric == "l1" and caps.delegate
    assert isinstance(matcher.backend, KernelMatcher) == compiled_available()
    assert make_matcher("faiss_flat").capabilities.delegate is False
    assert make_matcher("faiss_ivf").capabilities.exact is False


def test_a_required_compiled_backend_needs_a_delegating_matcher(team_memory):
    with pytest.raises(ValueError, match="^backend='compiled' needs exact L1 matchers that delegate"):
        LazyQPolicy(team_memory, matcher="faiss_flat", backend="compiled")
    with pytest.raises(ValueError, match="^backend must be one of"):
        LazyQPolicy(team_memory, backend="fused")
    native.set_enabled(False)
    try:
        policy = LazyQPolicy(team_memory, backend="compiled")
        with pytest.raises(ValueError, match="^backend='compiled' cannot run this configuration: the compiled kernels"):
            policy.act(situations_of(1))
        assert LazyQPolicy(team_memory).decide(situations_of(1).reshape(-1, 32))[0].shape == (5, 2)
    finally:
        native.set_enabled(True)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("name", LAZY_CONFIGS)
def test_every_lazy_config_on_cuda(name, team_memory):
    check_policy(lambda: lazy(name, team_memory.to("cuda")), situations_of().to("cuda"))


@needs_kernels
@pytest.mark.parametrize("aggregation", ["min", "mean", "max"])
def test_kernel_mean_order_equals_the_torch_comparator(aggregation):
    """LazyKernel with order="mean" (search and choose) picks rule.compare's candidate, on
    few utility levels (most bounds tie) and non-integer values (means summed in set order)."""
    from lazyq_torch.lazy.kernel import LazyKernel
    from lazyq_torch.lazy.rule import Sets, compare
    from lazyq_torch.aggregators import Aggregator
    from lazyq_torch.testing import sensor_situations

    generator = torch.Generator().manual_seed(7)
    situations = sensor_situations((400,), 16, seed=3)
    queries = torch.cat([sensor_situations((60,), 16, seed=4), situations[:20]])
    actions = torch.rand((400, 2), generator=generator)
    values = torch.randint(-1, 2, (400,), generator=generator).float() + 0.1 * torch.rand(400, generator=generator)
    kernel = LazyKernel(situations, actions, utilities=values)
    rules = [("random", (11, 12)), ("random", (13, 14))]
    candidates, similar, bounds, best = kernel.search(
        queries, 8, 4, candidate_rule=rules[0], key_rule=rules[1], aggregation=aggregation, order="mean"
    )
    sets = Sets(candidates, actions[candidates.clamp_min(0)], candidates >= 0, similar)
    from lazyq_torch.lazy.rule import bounds_of

    expected_bounds = bounds_of(values, sets, Aggregator(aggregation))
    assert torch.equal(bounds, expected_bounds)
    assert torch.equal(best, compare(expected_bounds, sets, values, "mean"))
    chosen = kernel.choose(
        queries,
        8,
        4,
        candidate_rule=rules[0],
        key_rule=rules[1],
        aggregation=aggregation,
        action_table=actions,
        order="mean",
    )
    assert torch.equal(chosen, actions[candidates.gather(1, best[:, None]).squeeze(1)])
    if aggregation != "mean":  # (with mean bounds the mean order changes nothing)
        assert not torch.equal(best, bounds.argmax(1))  # the order mattered somewhere


@needs_kernels
@pytest.mark.parametrize(("n", "k"), [(300, 5), (300, 1), (40, 3), (6, 5)])
def test_kernel_grid_candidates_choose_equals_search(n, k):
    """Grid candidates (an action grid in each robot's order): choose (min, pruned with the
    situation's nearest entries as witnesses) picks search()'s candidate, and search's sets are
    the generic key search's (the kernel k-NN over the keys [s_i, w a_i], the key rule's ties)."""
    from lazyq_torch.lazy.candidates import action_grid, grid_order
    from lazyq_torch.lazy.kernel import LazyKernel
    from lazyq_torch.matchers.ties import search_with_ties
    from lazyq_torch.testing import sensor_situations

    generator = torch.Generator().manual_seed(n + k)
    situations = sensor_situations((n,), 16, seed=n)
    queries = torch.cat([sensor_situations((50,), 16, seed=k), situations[: min(n, 10)]])
    actions = torch.rand((n, 2), generator=generator) * 2 - 1
    utilities = torch.multinomial(torch.tensor([0.2, 1.0, 0.1]), n, replacement=True, generator=generator).float() - 1
    grid = action_grid(5, 3)
    order = grid_order(queries.shape[0], grid.shape[0], "random", (3, 4), torch.device("cpu"))
    kernel = LazyKernel(situations, actions, utilities=utilities)
    from lazyq_torch.matchers.ties import draw_tie_seeds

    rules = [("random", (3, 4)), ("random", draw_tie_seeds(torch.Generator().manual_seed(9)))]
    candidates, similar, bounds, best = kernel.search(
        queries, grid.shape[0], k, candidate_rule=rules[0], key_rule=rules[1], aggregation="min", grid=grid
    )
    assert torch.equal(candidates, order)
    keys = torch.cat((queries[:, None, :].expand(-1, grid.shape[0], -1), grid[order]), dim=-1).reshape(-1, 18)
    memory_keys = torch.cat((situations, actions), dim=1)
    packed = kernels.pack(memory_keys)
    expected = search_with_ties(
        lambda rows, w: kernels.l1_topk(rows, packed, n, w),
        keys,
        k,
        n,
        tie_break="random",
        generator=torch.Generator().manual_seed(9),
    )[1]  # draws the key rule's seeds
    assert torch.equal(similar.reshape(-1, k), expected)
    chosen = kernel.choose(
        queries,
        grid.shape[0],
        k,
        candidate_rule=rules[0],
        key_rule=rules[1],
        aggregation="min",
        action_table=grid,
        grid=grid,
    )
    assert torch.equal(chosen, grid[order.gather(1, best[:, None]).squeeze(1)])


@needs_kernels
@pytest.mark.parametrize("tie_break", ["random", "index"])
def test_kernel_grid_orders_the_grid_as_grid_order(tie_break):
    """grid=... : the kernel orders the grid per robot by the candidates' tie rule exactly as
    lazy.candidates.grid_order does, and its bounds are the torch bounds of those sets."""
    from lazyq_torch.lazy.candidates import action_grid, grid_order
    from lazyq_torch.lazy.kernel import LazyKernel
    from lazyq_torch.testing import sensor_situations

    generator = torch.Generator().manual_seed(2)
    situations = sensor_situations((200,), 16, seed=1)
    queries = sensor_situations((70,), 16, seed=2)
    actions = torch.rand((200, 2), generator=generator)
    utilities = torch.randint(-1, 2, (200,), generator=generator).float()
    grid = action_grid(4, 3) * 0.5
    kernel = LazyKernel(situations, actions, utilities=utilities)
    seeds = (123, 456) if tie_break == "random" else (0, 0)
    rules = {"candidate_rule": (tie_break, seeds), "key_rule": ("random", (7, 8))}
    on_grid = kernel.search(queries, 12, 3, aggregation="min", grid=grid, **rules)
    order = grid_order(70, 12, tie_break, seeds if tie_break == "random" else None, torch.device("cpu"))
    assert torch.equal(on_grid[0], order)
    similar = on_grid[1]
    expected = masked_min(utilities[similar.clamp_min(0)], similar >= 0)
    assert torch.equal(on_grid[2], expected) and torch.equal(on_grid[3], expected.argmax(1))
    chosen = kernel.choose(queries, 12, 3, aggregation="min", action_table=grid, grid=grid, **rules)
    assert torch.equal(chosen, grid[order.gather(1, on_grid[3][:, None]).squeeze(1)])
    with pytest.raises(ValueError, match="n_candidates"):
        kernel.search(queries, 10, 3, grid=grid, **rules)


@needs_kernels
def test_with_utilities_shares_the_prepared_memory_and_checks_the_values():
    from lazyq_torch.lazy.kernel import LazyKernel
    from lazyq_torch.testing import sensor_situations

    situations = sensor_situations((50,), 8, seed=0)
    kernel = LazyKernel(situations, torch.rand(50, 2, generator=torch.Generator().manual_seed(0)))
    scored = kernel.with_utilities(torch.arange(50.0))
    assert (
        scored.packed is kernel.packed
        and kernel.utilities is None
        and torch.equal(scored.utilities, torch.arange(50.0))
    )
    fresh = LazyKernel(situations, kernel.actions, utilities=torch.arange(50.0))
    rules = {"candidate_rule": ("random", (1, 2)), "key_rule": ("random", (3, 4)), "aggregation": "min"}
    queries = sensor_situations((20,), 8, seed=1)
    for a, b in zip(scored.search(queries, 4, 3, **rules), fresh.search(queries, 4, 3, **rules)):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="finite"):
        kernel.with_utilities(torch.full((50,), float("nan")))
    with pytest.raises(ValueError, match="shape"):
        kernel.with_utilities(torch.zeros(49))
