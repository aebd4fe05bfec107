"""The lazy variants of docs/beyond.md: decision rules on hand-built memories, configs, end to end."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from lazyq_torch.app import CONFIG_DIR
from lazyq_torch.config import validate
from lazyq_torch.experiments.common import Context
from lazyq_torch.experiments.lazy import lazy_policy
from lazyq_torch.memory import LazyMemory
from lazyq_torch.lazy import LazyRule, LazyStages
from lazyq_torch.policies import LazyQPolicy
from lazyq_torch.policies.lazy_variants import VariantLazyQPolicy, action_grid, coherent_set_size, smooth_rings

VARIANT_CONFIGS = sorted(p.stem for p in (Path(CONFIG_DIR) / "policy").glob("lazy_*.yaml"))


def memory_of(situations, actions, utilities, counts=None, next_situations=None) -> LazyMemory:
    situations = torch.as_tensor(situations, dtype=torch.float32)
    return LazyMemory(
        situations=situations,
        actions=torch.as_tensor(actions, dtype=torch.float32),
        next_situations=situations
        if next_situations is None
        else torch.as_tensor(next_situations, dtype=torch.float32),
        utilities=torch.as_tensor(utilities, dtype=torch.int8),
        counts=None if counts is None else torch.as_tensor(counts, dtype=torch.int16),
    )


def random_memory(n: int = 120, d: int = 32, seed: int = 0) -> LazyMemory:
    g = torch.Generator().manual_seed(seed)
    actions = torch.stack((2 * torch.rand(n, generator=g) - 1, torch.rand(n, generator=g)), dim=1)
    return LazyMemory(
        situations=torch.rand(n, d, generator=g),
        actions=actions,
        next_situations=torch.rand(n, d, generator=g),
        utilities=torch.randint(-1, 2, (n,), generator=g, dtype=torch.int8),
        counts=torch.randint(0, 6, (n,), generator=g, dtype=torch.int16),
        metadata={"n_sectors": 16},
    )


# ---------------------------------------------------------------------------------- decision rules
@pytest.mark.parametrize("aggregator, set_size", [("min", 5), ("mean", 3), ("max", 1)])
def test_defaults_are_the_papers_rule(aggregator, set_size):
    memory = random_memory()
    queries = torch.rand(40, 32, generator=torch.Generator().manual_seed(1))  # continuous: no ties
    reference = LazyQPolicy(memory, aggregator=aggregator, set_size=set_size).decide(queries)
    variant = VariantLazyQPolicy(memory, aggregator=aggregator, set_size=set_size).decide(queries)
    assert torch.equal(reference[0], variant[0])
    assert torch.equal(reference[1], variant[1])


def two_actions_at_one_situation() -> LazyMemory:
    # Both entries sit at the query's situation; only the stored count tells them apart.
    return memory_of(
        situations=[[0.5, 0.0], [0.5, 0.0]], actions=[[0.0, 1.0], [0.5, 0.5]], utilities=[0, 0], counts=[3, 1]
    )


def test_count_utility_prefers_the_action_followed_by_more_observed_targets():
    policy = VariantLazyQPolicy(
        two_actions_at_one_situation(), n_candidates=2, set_size=1, utility="count", aggregator="mean"
    )
    actions, bounds = policy.decide(torch.tensor([[0.5, 0.0]] * 20))
    assert torch.equal(actions, torch.tensor([[0.0, 1.0]] * 20))
    assert sorted(bounds[0].tolist()) == [1.0, 3.0]


def test_sign_utility_ties_are_random_between_equidistant_candidates():
    policy = VariantLazyQPolicy(two_actions_at_one_situation(), n_candidates=2, set_size=1)
    actions, bounds = policy.decide(torch.tensor([[0.5, 0.0]] * 200))
    assert (bounds == 0).all()
    picked_first = (actions[:, 1] == 1.0).float().mean()
    assert 0.3 < picked_first < 0.7


def chain_memory() -> LazyMemory:
    """A: action x leads to B, action y to C (both reward 0); at B the reward is +1, at C -1."""
    A, B, C, B2, C2 = [0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [20.0, 0.0], [0.0, 20.0]
    return memory_of(
        situations=[A, A, B, C],
        actions=[[-0.5, 1.0], [0.5, 1.0], [0.0, 0.5], [0.0, 0.5]],
        utilities=[0, 0, 1, -1],
        counts=[1, 1, 2, 0],
        next_situations=[B, C, B2, C2],
    )


def test_dyna_value_sees_the_reward_two_steps_ahead():
    memory, query = chain_memory(), torch.tensor([[0.0, 0.0]] * 50)
    myopic = VariantLazyQPolicy(memory, n_candidates=2, set_size=1)
    actions, bounds = myopic.decide(query)
    assert (bounds == 0).all()  # one step ahead both actions are worth 0: a coin flip
    assert 0 < (actions[:, 0] == -0.5).sum() < 50
    dyna = VariantLazyQPolicy(memory, n_candidates=2, set_size=1, discount=0.5, n_sweeps=50)
    # Q(B) = 1 + 0.5 Q(B) -> 2 (B's successor is nearest to B itself), Q(x) = 0.5 * 2 = 1, Q(y) = -1.
    assert torch.allclose(dyna.values, torch.tensor([1.0, -1.0, 2.0, -2.0]), atol=1e-4)
    actions, _ = dyna.decide(query)
    assert torch.equal(actions, torch.tensor([[-0.5, 1.0]] * 50))


def test_grid_candidates_propose_actions_the_memory_never_stored_near_the_query():
    # At situation 0 the memory stored (1, 1) -> +1 and (-1, 0) -> -1. The grid actions whose
    # nearest key is the +1 entry, (1, 1) and the never-stored (1, 0), share the best bound:
    # the choice is a random one of them per query, never the stored-only action set.
    memory = memory_of(situations=[[0.0], [0.0]], actions=[[1.0, 1.0], [-1.0, 0.0]], utilities=[1, -1])
    policy = VariantLazyQPolicy(
        memory, set_size=1, candidates="grid", grid_rotations=3, grid_forwards=2, action_weight=1.0
    )
    actions, bounds = policy.decide(torch.zeros(60, 1))
    assert bounds.shape == (60, 6)
    grid = action_grid(3, 2)
    assert ((actions[:, None, :] == grid[None]).all(-1)).any(-1).all()
    best = {tuple(a) for a in actions.tolist()}
    assert (1.0, 0.0) in best and best <= {(1.0, 1.0), (1.0, 0.0), (0.0, 1.0)}
    assert (bounds.max(dim=1).values == 1).all()
    assert torch.equal(grid, torch.tensor([[-1.0, 0.0], [-1.0, 1.0], [0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]]))


def test_order_mean_breaks_ties_of_the_lower_bound():
    # Action a (3 entries): utilities 0, 1, 1; action b (3 entries): 0, 0, 0. min = 0 for both.
    memory = memory_of(
        situations=[[0.0]] * 6, actions=[[0.2, 1.0]] * 3 + [[-0.2, 1.0]] * 3, utilities=[0, 1, 1, 0, 0, 0]
    )
    queries = torch.zeros(100, 1)
    nearest = VariantLazyQPolicy(memory, n_candidates=6, set_size=3).decide(queries)[0]
    assert 0 < (nearest[:, 0] == 0.2).sum() < 100  # the paper: a random one of the tied candidates
    by_mean = VariantLazyQPolicy(memory, n_candidates=6, set_size=3, order="mean").decide(queries)[0]
    assert torch.equal(by_mean, torch.tensor([[0.2, 1.0]] * 100))


def test_situation_baseline_turns_counts_into_advantages():
    # A rich situation 0 (actions A, B: counts 5, 6) and a poor situation 9 (C, D: counts 1, 3).
    A, B, C, D = [-1.0, 0.0], [-1.0, 1.0], [1.0, 0.0], [1.0, 1.0]
    memory = memory_of(
        situations=[[0.0], [0.0], [9.0], [9.0]], actions=[A, B, C, D], utilities=[0, 0, 0, 0], counts=[5, 6, 1, 3]
    )
    options = dict(
        utility="count",
        aggregator="mean",
        set_size=1,
        candidates="grid",
        grid_rotations=2,
        grid_forwards=2,
        action_weight=10.0,
    )
    advantage = VariantLazyQPolicy(memory, baseline="situation", baseline_size=2, **options)
    assert torch.allclose(advantage.values, torch.tensor([-0.5, 0.5, -1.0, 1.0]))
    # In the poor situation, grid action B's similar set is the rich situation's B entry: a raw
    # count prefers B for the targets that were around there; the advantage prefers D, the best
    # action where the robot is.
    query = torch.full((10, 1), 8.9)
    assert torch.equal(VariantLazyQPolicy(memory, **options).decide(query)[0], torch.tensor([B] * 10))
    assert torch.equal(advantage.decide(query)[0], torch.tensor([D] * 10))


def test_coherence_rule_chooses_k_from_the_memory():
    # Negatives in one region, nulls in another: the real memory's negative sets stay at p- while
    # an incoherent memory's grow as 1 - (1 - p-)^k; the relative deficit grows with k here.
    situations = [[0.0]] * 10 + [[5.0]] * 30
    memory = memory_of(situations=situations, actions=[[0.0, 0.5]] * 40, utilities=[-1] * 10 + [0] * 30)
    assert coherent_set_size(memory, set_sizes=[2, 3, 4, 6]) == 6
    assert coherent_set_size(memory, set_sizes=[100]) == 1  # nothing fits: k = 1
    policy = VariantLazyQPolicy(memory, set_size_rule="coherence", coherence_set_sizes=[2, 3, 4])
    assert policy.set_size == 4
    no_negatives = memory_of(situations=situations, actions=[[0.0, 0.5]] * 40, utilities=[0] * 40)
    assert coherent_set_size(no_negatives, set_sizes=[3, 2, 5]) == 2


def one_hot_ring(sector: int, n_sectors: int = 8, value: float = 1.0) -> list[float]:
    ring = [0.0] * n_sectors
    ring[sector] = value
    return ring


def test_smooth_rings_keeps_mass_and_makes_neighbouring_sectors_near():
    rings = torch.tensor([one_hot_ring(0), one_hot_ring(1), one_hot_ring(4), [0.0] * 8])
    smooth = smooth_rings(rings, 1.0, 8)
    assert torch.allclose(smooth.sum(1), rings.sum(1))
    assert torch.equal(smooth[3], torch.zeros(8))  # nothing sensed stays nothing sensed
    raw_near, raw_far = (rings[0] - rings[1]).abs().sum(), (rings[0] - rings[2]).abs().sum()
    assert raw_near == raw_far == 2.0  # raw L1: every other sector is equally far
    near, far = (smooth[0] - smooth[1]).abs().sum(), (smooth[0] - smooth[2]).abs().sum()
    assert near < 0.8 and far > 1.7  # tails of the blur overlap a little even 4 sectors apart
    # Cyclic: sector 7 is next to sector 0.
    assert torch.allclose((smooth_rings(torch.tensor([one_hot_ring(7)]), 1.0, 8)[0] - smooth[0]).abs().sum(), near)
    # Two rings of a 16-d situation are blurred separately.
    two = smooth_rings(torch.tensor([one_hot_ring(0) + one_hot_ring(4, value=0.5)]), 1.0, 8)[0]
    assert torch.allclose(two[:8], smooth[0]) and torch.allclose(two[8:].sum(), torch.tensor(0.5))
    with pytest.raises(ValueError, match="multiple"):
        smooth_rings(torch.zeros(2, 12), 1.0, 8)


def test_ring_smoothing_lets_a_memory_generalise_across_bearings():
    # The memory saw a target in sector 1 (action x: +1) and in sector 5 (action y: -1). A query
    # with the target in sector 2 is equally far from both raw situations (a random choice); on
    # blurred rings it is nearer to sector 1, whose action is taken.
    x, y = [0.5, 1.0], [-0.5, 1.0]
    memory = memory_of(situations=[one_hot_ring(1), one_hot_ring(5)], actions=[x, y], utilities=[1, -1])
    memory.metadata["n_sectors"] = 8
    queries = torch.tensor([one_hot_ring(2)] * 100)
    raw = VariantLazyQPolicy(memory, n_candidates=1, set_size=1).decide(queries)[0]
    assert 0 < (raw[:, 0] == 0.5).sum() < 100
    smooth = VariantLazyQPolicy(memory, n_candidates=1, set_size=1, ring_smoothing=1.0)
    assert smooth.n_sectors == 8
    assert torch.equal(smooth.decide(queries)[0], torch.tensor([x] * 100))
    assert torch.equal(smooth.act(torch.tensor([[one_hot_ring(0)]]))[0, 0], torch.tensor(x))


def test_each_option_belongs_to_one_part_and_unknown_ones_are_refused():
    policy = VariantLazyQPolicy(random_memory(), set_size=3, utility="count", ring_smoothing=1.0, order="mean")
    stages = policy.stages
    assert (stages.rule.set_size, stages.values.utility, stages.transform.ring_smoothing, stages.rule.order) == (
        3,
        "count",
        1.0,
        "mean",
    )
    assert LazyStages.from_options(**stages.options()) == stages
    base = LazyStages(rule=LazyRule(set_size=2, aggregator="max"))
    assert VariantLazyQPolicy(random_memory(), base).rule.aggregator.name == "max"
    replaced = VariantLazyQPolicy(random_memory(), base, set_size=4).rule
    assert (replaced.set_size, replaced.aggregator.name) == (4, "max")
    for old in ("secondary", "aggregation", "fused"):
        with pytest.raises(TypeError, match=f"^unknown lazy-Q option '{old}'"):
            VariantLazyQPolicy(random_memory(), **{old: "mean"})


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"utility": "reward"}, "utility"),
        ({"candidates": "all"}, "candidates"),
        ({"order": "max"}, "^order must be one of"),
        ({"set_size": 0}, "^set_size must be an integer >= 1"),
        ({"situation_dim": 0}, "^situation_dim must be null or an integer >= 1"),
        ({"aggregator": "median"}, "median"),
        ({"aggregator": "inverse_distance"}, "^aggregator 'inverse_distance' weighs by distance"),
        ({"discount": 1.0, "n_sweeps": 3}, "discount"),
        ({"discount": 0.5}, "n_sweeps"),
        ({"baseline": "state"}, "baseline"),
        ({"set_size_rule": "auto"}, "set_size_rule"),
        ({"ring_smoothing": -1.0}, "ring_smoothing"),
    ],
)
def test_bad_options_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        VariantLazyQPolicy(random_memory(), **kwargs)


def test_count_utility_needs_counts():
    memory = random_memory()
    without = LazyMemory(
        situations=memory.situations,
        actions=memory.actions,
        next_situations=memory.next_situations,
        utilities=memory.utilities,
    )
    with pytest.raises(ValueError, match="counts"):
        VariantLazyQPolicy(without, utility="count")


def test_batched_shapes_and_the_collective_dimension():
    policy = VariantLazyQPolicy(
        random_memory(),
        situation_dim=16,
        utility="count",
        aggregator="mean",
        discount=0.5,
        n_sweeps=3,
        candidates="grid",
    )
    actions = policy.act(torch.rand(2, 3, 32))
    assert actions.shape == (2, 3, 2)
    assert policy.values.shape == (120,)


# ---------------------------------------------------------------------------------- configs
def composed(*overrides: str):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.mark.parametrize("name", VARIANT_CONFIGS)
def test_every_lazy_policy_config_composes_and_instantiates(name, tmp_path):
    cfg = composed(f"policy={name}")
    validate(cfg)
    ctx = Context(cfg=cfg, out_dir=tmp_path, device=torch.device("cpu"))
    policy = lazy_policy(ctx, cfg.policy, memory=random_memory())
    assert isinstance(policy, LazyQPolicy)
    assert policy.act(torch.rand(4, 32)).shape == (4, 2)
    if name != "lazy_q":
        assert isinstance(policy, VariantLazyQPolicy)
        assert "docs/beyond.md" in (Path(CONFIG_DIR) / "policy" / f"{name}.yaml").read_text()


def test_beyond_experiment_composes_every_variant():
    cfg = composed("experiment=beyond")
    validate(cfg)
    assert set(cfg.experiment.variants) == set(VARIANT_CONFIGS)
    assert set(cfg.experiment.baselines) == {"random", "center_of_gravity", "acmommt"}
    assert OmegaConf.select(cfg, "experiment.fig9.n_runs") >= 30


# ---------------------------------------------------------------------------------- end to end
def test_beyond_runs_end_to_end(tmp_path):
    completed = subprocess.run(
        [
            sys.executable,
            "-m",
            "lazyq_torch",
            "experiment=beyond",
            f"hydra.run.dir={tmp_path}",
            "tensorboard=false",
            "progress=false",
            "experiment.fig9.n_runs=2",
            "experiment.fig9.n_runs_baselines=2",
            "experiment.fig9.n_steps=4",
            "experiment.fig9.memory_size=40",
            "experiment.fig11.robots=[2]",
            "experiment.fig11.radii=[2]",
            "experiment.fig11.n_runs=2",
            "experiment.fig11.n_steps=4",
            "experiment.fig11.memories.cooperative.n_steps=10",
            "experiment.fig11.memories.collective.n_steps=40",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert completed.returncode == 0, completed.stderr[-3000:]
    with open(tmp_path / "summary.csv") as handle:
        summary = list(csv.DictReader(handle))
    policies = {(row["part"], row["policy"]) for row in summary}
    for name in VARIANT_CONFIGS:
        assert ("fig9", name) in policies
        assert ("fig11", f"{name}:cooperative") in policies and ("fig11", f"{name}:collective") in policies
    assert ("fig9", "center_of_gravity") in policies and ("fig11", "acmommt") in policies
    with open(tmp_path / "comparisons.csv") as handle:
        comparisons = list(csv.DictReader(handle))
    assert len(comparisons) == 2 * len(VARIANT_CONFIGS)
    for name in ("results.csv", "fig11_cells.csv", "memories.csv", "beyond_fig9.png", "beyond_fig11.png"):
        assert (tmp_path / name).stat().st_size > 0


def test_probe_example_compares_variants_on_the_same_worlds():
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "examples"))
    try:
        from beyond_probe import probe
    finally:
        sys.path.pop(0)
    results = probe([{}, {"ring_smoothing": 2.0}], n_runs=2, n_steps=5)
    assert list(results) == ["center_of_gravity", "{}", '{"ring_smoothing": 2.0}']
    assert all(len(v) == 2 and all(0.0 <= x <= 1.0 for x in v) for v in results.values())
    again = probe([{}], n_runs=1, n_steps=5)
    assert again["{}"][0] == results["{}"][0]  # seeded: the same world and memory give the same run
