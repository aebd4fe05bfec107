"""The decision rule of docs/design.md §4 on hand-built memories where the answer is known."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from lazyq_torch.memory import LazyMemory
from lazyq_torch.policies import LazyQPolicy

D = 4


def memory_of(situations, actions, utilities, device="cpu") -> LazyMemory:
    situations = torch.tensor(situations, dtype=torch.float32, device=device)
    return LazyMemory(
        situations=situations,
        actions=torch.tensor(actions, dtype=torch.float32, device=device),
        next_situations=situations.clone(),
        utilities=torch.tensor(utilities, dtype=torch.int8, device=device),
    )


def two_candidate_memory(device):
    """Two candidates near the query (all-zero situation): A at 0.1 proposing (0.5, 0.5), B at 0.2
    proposing (-0.5, 0.2). In key space A's similar set holds two more entries with A's action
    and a -1; B's holds two with B's action and only 0s. Every other entry is 0.5 or more away."""
    a_action, b_action = [0.5, 0.5], [-0.5, 0.2]
    situations = [[0.1, 0, 0, 0], [0.2, 0, 0, 0], [0.5, 0, 0, 0], [0, 0, 0.5, 0], [0, 0.5, 0, 0], [0, 0, 0, 0.5]]
    actions = [a_action, b_action, a_action, a_action, b_action, b_action]
    utilities = [0, 0, -1, 0, 0, 0]
    return memory_of(situations, actions, utilities, device)


@pytest.mark.parametrize("backend", ["torch", "auto"])
def test_a_set_with_a_negative_loses_to_an_all_null_set(device, backend):
    memory = two_candidate_memory(device)
    policy = LazyQPolicy(memory, n_candidates=2, set_size=3, aggregator="min", backend=backend)
    query = torch.zeros(1, D, device=device)
    actions, bounds = policy.decide(query)
    # candidate nearest first: A (0.1 away) then B (0.2 away)
    assert bounds.tolist() == [[-1.0, 0.0]]
    torch.testing.assert_close(actions, torch.tensor([[-0.5, 0.2]], device=device))


def test_ties_go_to_the_nearest_candidate(device):
    memory = two_candidate_memory(device)
    memory = LazyMemory(
        situations=memory.situations,
        actions=memory.actions,
        next_situations=memory.next_situations,
        utilities=torch.zeros(len(memory), dtype=torch.int8, device=device),
    )
    policy = LazyQPolicy(memory, n_candidates=2, set_size=3)
    actions, bounds = policy.decide(torch.zeros(5, D, device=device))
    assert (bounds == 0).all()
    torch.testing.assert_close(actions, torch.tensor([[0.5, 0.5]], device=device).expand(5, 2))


def test_equidistant_candidates_are_chosen_at_random(device):
    # 20 "nothing sensed" entries with different actions, all with utility 0: every query ties.
    memory = memory_of([[0.0] * D] * 20, [[i / 20, 0.5] for i in range(20)], [0] * 20, device)
    policy = LazyQPolicy(memory, n_candidates=5, set_size=1, seed=3)
    actions, _ = policy.decide(torch.zeros(400, D, device=device))
    chosen = set(actions[:, 0].tolist())
    assert len(chosen) >= 15  # index order would always pick the first entry


@pytest.mark.parametrize("reduction, expected", [("min", 1), ("mean", 0), ("max", 0)])
def test_aggregator_choice_changes_the_decision(device, reduction, expected):
    # candidate 0 (nearest) proposes X, its similar set is {+1, +1, -1}; candidate 1 proposes Y,
    # its set is {0, 0, 0}: min prefers Y (-1 < 0), mean (1/3 > 0) and max (1 > 0) prefer X.
    x_action, y_action = [0.9, 0.9], [-0.9, 0.1]
    situations = [[0.1, 0, 0, 0], [0.2, 0, 0, 0], [0.5, 0, 0, 0], [0, 0, 0.5, 0], [0, 0.5, 0, 0], [0, 0, 0, 0.5]]
    actions = [x_action, y_action, x_action, x_action, y_action, y_action]
    memory = memory_of(situations, actions, [1, 0, 1, -1, 0, 0], device)
    policy = LazyQPolicy(memory, n_candidates=2, set_size=3, aggregator=reduction)
    actions_out, _ = policy.decide(torch.zeros(1, D, device=device))
    want = torch.tensor([x_action if expected == 0 else y_action], device=device)
    torch.testing.assert_close(actions_out, want)


def dyadic_memory(n=300, d=8, seed=0, device="cpu") -> LazyMemory:
    """Values on a 1/8 grid: every L1 sum is exact in float32, so summation order cannot matter."""
    gen = torch.Generator().manual_seed(seed)
    situations = torch.randint(0, 9, (n, d), generator=gen).float() / 8
    actions = torch.stack(
        (torch.randint(-8, 9, (n,), generator=gen) / 8, torch.randint(0, 9, (n,), generator=gen) / 8), 1
    )
    utilities = torch.randint(-1, 2, (n,), generator=gen).to(torch.int8)
    return LazyMemory(
        situations=situations.to(device),
        actions=actions.float().to(device),
        next_situations=situations.to(device),
        utilities=utilities.to(device),
    )


@pytest.mark.parametrize("matcher", ["cdist", "faiss_flat"])
def test_the_default_backend_equals_the_reference(device, matcher):
    """Same sets and decisions; index tie-breaking makes both paths deterministic to compare."""
    from functools import partial

    from lazyq_torch.matchers import MATCHERS

    memory = dyadic_memory(device=device)
    queries = dyadic_memory(n=64, seed=1, device=device).situations
    generic = LazyQPolicy(memory, matcher=partial(MATCHERS[matcher], tie_break="index"), backend="torch")
    fused = LazyQPolicy(memory, matcher=partial(MATCHERS["cdist"], tie_break="index"))
    actions_g, bounds_g = generic.decide(queries)
    actions_f, bounds_f = fused.decide(queries)
    assert torch.equal(bounds_f, bounds_g)
    assert torch.equal(actions_f, actions_g)


def test_memory_smaller_than_k_and_K_pads_and_still_decides(device):
    memory = memory_of([[0.1, 0, 0, 0], [0.5, 0, 0, 0]], [[0.2, 0.3], [0.4, 0.5]], [0, -1], device)
    policy = LazyQPolicy(memory, n_candidates=10, set_size=5)
    actions, bounds = policy.decide(torch.zeros(3, D, device=device))
    assert torch.isinf(bounds[:, 2:]).all() and (bounds[:, 2:] < 0).all()
    torch.testing.assert_close(actions, torch.tensor([[0.2, 0.3]] * 3, device=device))


def test_collective_learner_uses_the_targets_ring_only(device):
    memory = dyadic_memory(d=8, device=device)
    policy = LazyQPolicy(memory, situation_dim=4)
    assert policy.memory.dim == 4
    queries = torch.rand(2, 3, 8, device=device)
    changed = queries.clone()
    changed[..., 4:] = torch.rand(2, 3, 4, device=device)  # the robots ring must not matter
    torch.testing.assert_close(policy.act(queries), LazyQPolicy(memory, situation_dim=4).act(changed))
    assert policy.act(queries).shape == (2, 3, 2)


def test_bad_inputs_are_refused(device):
    memory = dyadic_memory(d=8, device=device)
    with pytest.raises(ValueError, match=r"\(\.\.\., 8\).*D=8.*\(2, 5\)"):
        LazyQPolicy(memory).act(torch.zeros(2, 5, device=device))
    bad = torch.zeros(2, 8, device=device)
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        LazyQPolicy(memory).act(bad)
    with pytest.raises(ValueError, match="situation_dim"):
        LazyQPolicy(memory, situation_dim=9)
    with pytest.raises(ValueError, match="n_candidates"):
        LazyQPolicy(memory, n_candidates=0)
    with pytest.raises(ValueError, match="set_size"):
        LazyQPolicy(memory, set_size=0)


def test_lazy_policy_in_the_simulator_beats_random():
    """The paper's first check (section 6.2): lazy Q on a informative memory beats random actions."""
    from lazyq_torch.experiments.runner import rollout
    from lazyq_torch.memory import explore
    from lazyq_torch.policies import RandomPolicy
    from lazyq_torch.sim import CMOMMT

    # The paper's memory size (900 entries of one robot among 20 static targets). Measured gaps
    # over random on these 8 paired worlds: 0.25 (memory seed 1), 0.13 (seed 2, used here);
    # a 600-entry memory of seed 1 gives only 0.03: lazy Q depends strongly on its memory.
    memory = explore(CMOMMT(1, 1, 20, arena_radius=1.5, static_targets=True, seed=2), RandomPolicy(0.05), 900)
    test = CMOMMT(8, 10, 10, arena_radius=5.0, seed=2)
    lazy = rollout(test, LazyQPolicy(memory), 300, seed=2).performance
    random = rollout(test, RandomPolicy(0.05), 300, seed=2).performance
    assert (lazy - random).mean() > 0.05


def test_fig9_end_to_end_tiny(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "lazyq_torch",
            "experiment=fig9",
            f"hydra.run.dir={tmp_path}",
            "experiment.memory_sizes=[30,60]",
            "experiment.n_runs=3",
            "experiment.n_runs_lazy=2",
            "experiment.n_steps=25",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    import csv

    rows = list(csv.DictReader(open(tmp_path / "results.csv")))
    lazy = [r for r in rows if r["policy"] == "lazy_q"]
    assert {(r["memory_size"], r["run"]) for r in lazy} == {("30", "0"), ("30", "1"), ("60", "0"), ("60", "1")}
    assert {r["policy"] for r in rows} == {"lazy_q", "random", "center_of_gravity", "acmommt"}
    memories = list(csv.DictReader(open(tmp_path / "memories.csv")))
    assert len(memories) == 2 and all(
        abs(float(m["p_positive"]) + float(m["p_null"]) + float(m["p_negative"]) - 1) < 1e-9 for m in memories
    )
    assert (tmp_path / "fig9.png").exists()
    loaded = LazyMemory.load(tmp_path / "memory_run0.safetensors")
    assert len(loaded) == 60

    # the saved memory can be reused: memory.path loads it instead of exploring
    again = subprocess.run(
        [
            sys.executable,
            "-m",
            "lazyq_torch",
            "policy=lazy_q",
            f"memory.path={tmp_path / 'memory_run0.safetensors'}",
            f"hydra.run.dir={tmp_path / 'reuse'}",
            "experiment.n_runs=2",
            "experiment.n_steps=10",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert "lazy_q" in again.stdout
