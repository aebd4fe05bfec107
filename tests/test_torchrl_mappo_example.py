"""examples/torchrl_mappo.py --quick: TorchRL's MAPPO trains on CMOMMTTorchRLEnv, is evaluated
against the random and center-of-gravity policies on the same seeds, and writes its table and PNG."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("torchrl")

from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from lazyq_torch.experiments.runner import rollout  # noqa: E402
from lazyq_torch.policies import CenterOfGravityPolicy, RandomPolicy  # noqa: E402
from lazyq_torch.sim import CMOMMT  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "torchrl_mappo.py"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("torchrl_mappo", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(spec.name, None)


def test_quick_run_trains_evaluates_and_plots(example, tmp_path, capsys):
    # About 10 s on 2 cores (5 of them importing TorchRL).
    png = tmp_path / "mappo.png"
    results = example.main(["--quick", "--out", str(png)])
    printed = capsys.readouterr().out

    assert list(results) == ["MAPPO", "random", "center of gravity"]
    config = example.Config(**example.QUICK)
    for name, performance in results.items():
        assert performance.shape == (config.eval_envs,), name
        assert ((performance >= 0) & (performance <= 1)).all(), name
        mean, half = example.summary(performance)
        assert f"{mean:.4f}" in printed and f"[{mean - half:.4f}, {mean + half:.4f}]" in printed, name
    assert printed.count("iteration ") == config.n_iters

    # The baselines ran on the evaluation seed's environments, as the runner gives them directly.
    world = example.world(config)
    for name, policy in (("random", RandomPolicy(p_change=0.05)), ("center of gravity", CenterOfGravityPolicy())):
        sim = CMOMMT(n_envs=config.eval_envs, **world)
        expected = rollout(sim, policy, config.eval_steps, seed=config.eval_seed).performance
        assert torch.equal(results[name], expected), name
    # The paper's ordering of the two baselines (Fig. 9): seeking targets beats wandering.
    assert results["center of gravity"].mean() > results["random"].mean() + 0.05

    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_learned_policy_acts_deterministically_in_the_action_box(example):
    config = example.Config(**example.QUICK)
    env = example.CMOMMTTorchRLEnv(n_envs=3, max_steps=10, **example.world(config))
    actor, _ = example.make_modules(env, config)
    policy = example.LearnedPolicy(actor)
    situations = env.reset()["agents", "observation"]
    actions = policy.act(situations)
    assert actions.shape == (3, config.n_robots, 2)
    assert (actions[..., 0].abs() <= 1).all() and (actions[..., 1] >= 0).all() and (actions[..., 1] <= 1).all()
    assert torch.equal(actions, policy.act(situations))  # the mode, not a sample
    with set_exploration_type(ExplorationType.RANDOM):  # the collector's samples differ from the mode
        sampled = actor(TensorDict({("agents", "observation"): situations}, batch_size=[3]))["agents", "action"]
    assert sampled.shape == actions.shape and not torch.equal(sampled, actions)
