"""CMOMMTParallelEnv: PettingZoo's own conformance and seed checkers, plus agreement with the simulator."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

pytest.importorskip("pettingzoo")
pytest.importorskip("gymnasium")

from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402

from lazyq_torch.envs import CMOMMTParallelEnv  # noqa: E402
from lazyq_torch.sim import CMOMMT  # noqa: E402

SIM_KWARGS = dict(n_robots=3, n_targets=5, arena_radius=2.0, sensor_range=1.0, seed=7)
"""A small, dense world: robots sense targets often, so rewards are not all zero."""


def make_env(**kwargs) -> CMOMMTParallelEnv:
    return CMOMMTParallelEnv(**{**SIM_KWARGS, "max_steps": 50, **kwargs})


def rollout_actions(env: CMOMMTParallelEnv, n_steps: int, seed: int = 0) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [
        {agent: rng.uniform([-1.0, 0.0], [1.0, 1.0]).astype(np.float32) for agent in env.possible_agents}
        for _ in range(n_steps)
    ]


def test_parallel_api_test(device):
    # num_cycles > max_steps, so the checker also sees the truncation and the empty agent list.
    parallel_api_test(make_env(device=device, max_steps=30), num_cycles=40)


def test_parallel_seed_test():
    parallel_seed_test(lambda: make_env(max_steps=30), num_cycles=40)


def test_reset_seed_makes_episodes_deterministic():
    env_a, env_b = make_env(seed=0), make_env(seed=1)  # different constructor seeds
    actions = rollout_actions(env_a, 20)
    trajectories = []
    for env in (env_a, env_b, env_a):
        observations, _ = env.reset(seed=123)
        steps = [observations]
        for action in actions:
            steps.append(env.step(action)[0])
        trajectories.append(steps)
    for first, second, third in zip(*trajectories):
        for agent in env_a.possible_agents:
            np.testing.assert_array_equal(first[agent], second[agent])
            np.testing.assert_array_equal(first[agent], third[agent])
    other, _ = env_a.reset(seed=124)
    assert any(not np.array_equal(other[a], trajectories[0][0][a]) for a in env_a.possible_agents)


def test_spaces():
    env = make_env()
    for agent in env.possible_agents:
        observation_space, action_space = env.observation_space(agent), env.action_space(agent)
        assert observation_space is env.observation_space(agent)
        assert action_space is env.action_space(agent)
        assert observation_space.shape == (2 * 16,) and observation_space.dtype == np.float32
        np.testing.assert_array_equal(action_space.low, [-1.0, 0.0])
        np.testing.assert_array_equal(action_space.high, [1.0, 1.0])
        assert action_space.dtype == np.float32
    assert env.possible_agents == ["robot_0", "robot_1", "robot_2"]
    assert env.metadata == {"name": "cmommt_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}


def test_observations_rewards_infos_match_the_simulator(device):
    env = make_env(device=device)
    reference = CMOMMT(n_envs=1, device=device, **SIM_KWARGS)
    observations, infos = env.reset(seed=3)
    situations = reference.reset(seed=3)
    rewards_seen = set()
    for action in rollout_actions(env, 40):
        for i, agent in enumerate(env.possible_agents):
            assert observations[agent].dtype == np.float32 and observations[agent].shape == (32,)
            np.testing.assert_array_equal(observations[agent], situations[0, i].cpu().numpy())
            assert env.observation_space(agent).contains(observations[agent])
            assert infos[agent]["count"] == int(reference.count[0])
            assert infos[agent]["observed_fraction"] == pytest.approx(reference.observed.float().mean().item())
        observations, rewards, terminations, truncations, infos = env.step(action)
        stacked = torch.from_numpy(np.stack([action[agent] for agent in env.possible_agents]))[None]
        result = reference.step(stacked.to(device))
        situations = result.situations
        team_reward = float(result.reward[0])
        rewards_seen.add(team_reward)
        assert rewards == {agent: team_reward for agent in env.possible_agents}
        assert terminations == {agent: False for agent in env.possible_agents}
    assert rewards_seen - {0.0}, "the rollout never changed the team count: the comparison is too weak"


def test_truncation_at_max_steps():
    env = make_env(max_steps=5)
    env.reset(seed=0)
    for step, action in enumerate(rollout_actions(env, 5), start=1):
        assert env.agents == env.possible_agents
        _, _, terminations, truncations, _ = env.step(action)
        assert truncations == {agent: step == 5 for agent in env.possible_agents}
        assert not any(terminations.values())
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    assert env.agents == env.possible_agents


def test_step_refuses_bad_actions():
    env = make_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="missing"):
        env.step({"robot_0": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="shape"):
        env.step({agent: np.zeros(3, np.float32) for agent in env.agents})


def test_render_rgb_array():
    env = make_env(render_mode="rgb_array")
    env.reset(seed=0)
    image = env.render()
    assert image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8
    assert image.shape[0] > 0 and image.shape[1] > 0
    assert image.min() < image.max()  # something is drawn
    with pytest.warns(UserWarning, match="render_mode"):
        assert make_env().render() is None  # render_mode=None: nothing to render
    with pytest.raises(ValueError, match="render_mode"):
        make_env(render_mode="human")


def run_python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120)


def test_core_never_imports_pettingzoo():
    result = run_python(
        """
        import sys
        import lazyq_torch, lazyq_torch.sim, lazyq_torch.envs
        assert "pettingzoo" not in sys.modules, "pettingzoo imported by the core"
        """
    )
    assert result.returncode == 0, result.stderr


def test_clear_import_error_without_pettingzoo():
    result = run_python(
        """
        import sys
        sys.modules["pettingzoo"] = None  # makes `import pettingzoo` fail as if not installed
        import lazyq_torch.envs
        try:
            lazyq_torch.envs.CMOMMTParallelEnv
        except ImportError as err:
            print(err)
        else:
            raise SystemExit("no ImportError")
        """
    )
    assert result.returncode == 0, result.stderr
    assert "pip install 'lazyq_torch[envs]'" in result.stdout
