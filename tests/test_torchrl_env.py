"""CMOMMTTorchRLEnv: TorchRL's own spec checker, per-environment reset, batch independence, devices,
seeding, and agreement with stepping the simulator directly (issue 16, item 1)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
import torch

pytest.importorskip("torchrl")

from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import check_env_specs, step_mdp  # noqa: E402

from lazyq_torch.envs import CMOMMTTorchRLEnv  # noqa: E402
from lazyq_torch.sim import CMOMMT, observed_fraction  # noqa: E402

WORLD = dict(n_robots=3, n_targets=5, arena_radius=2.0, seed=7)
"""A small, dense world: robots sense targets often, so rewards are not all zero."""


def make_env(n_envs: int = 4, **kwargs) -> CMOMMTTorchRLEnv:
    return CMOMMTTorchRLEnv(n_envs=n_envs, **{**WORLD, "max_steps": 50, **kwargs})


def make_sim(n_envs: int = 4, **kwargs) -> CMOMMT:
    return CMOMMT(n_envs=n_envs, **{**WORLD, **kwargs})


def seeded_actions(n_steps: int, n_envs: int, n_robots: int, seed: int = 0) -> torch.Tensor:
    """(T, E, R, 2) actions in the action box, from a fixed torch generator."""
    generator = torch.Generator().manual_seed(seed)
    actions = torch.rand(n_steps, n_envs, n_robots, 2, generator=generator)
    actions[..., 0] = 2.0 * actions[..., 0] - 1.0
    return actions


class Replay:
    """A rollout policy that writes the given actions (T, E, R, 2), one step per call."""

    def __init__(self, actions: torch.Tensor) -> None:
        self.actions, self.t = actions, 0

    def __call__(self, tensordict):
        tensordict.set(("agents", "action"), self.actions[self.t].to(tensordict.device))
        self.t += 1
        return tensordict


def test_check_env_specs(device):
    check_env_specs(make_env(device=device), seed=0)


def test_check_env_specs_across_a_truncation(device):
    # The checker's rollout is 3 steps long: with max_steps=2 it crosses a truncation.
    check_env_specs(make_env(device=device, max_steps=2), break_when_any_done="both")


def test_keys_shapes_and_multi_agent_layout():
    env = make_env(n_envs=6, n_sectors=8)
    assert env.batch_size == torch.Size([6]) and env.n_agents == 3
    assert env.group_map == {"agents": ["robot_0", "robot_1", "robot_2"]}
    assert env.action_key == ("agents", "action") and env.reward_key == ("agents", "reward")
    assert set(env.done_keys) == {"done", "terminated", "truncated"}
    assert env.observation_spec["agents", "observation"].shape == (6, 3, 16)
    action = env.full_action_spec["agents", "action"]
    assert action.shape == (6, 3, 2)
    assert torch.equal(action.space.low[0, 0], torch.tensor([-1.0, 0.0]))
    assert torch.equal(action.space.high[0, 0], torch.tensor([1.0, 1.0]))
    assert env.full_reward_spec["agents", "reward"].shape == (6, 3, 1)
    assert env.full_done_spec["done"].shape == (6, 1)


def test_random_rollout_on_the_device(device):
    env = make_env(n_envs=5, device=device, max_steps=7)
    rollout = env.rollout(16, break_when_any_done=False)  # env.rand_action: uniform in the action box
    assert rollout.batch_size == torch.Size([5, 16])
    for key, value in rollout.items(include_nested=True, leaves_only=True):
        assert value.device == torch.device(device), key
    actions = rollout["agents", "action"]
    assert (actions[..., 0].abs() <= 1).all() and (actions[..., 1] >= 0).all() and (actions[..., 1] <= 1).all()
    assert actions.std() > 0.2  # really random, not a constant
    reward = rollout["next", "agents", "reward"]
    assert reward.shape == (5, 16, 3, 1) and set(reward.unique().tolist()) <= {-1.0, 0.0, 1.0}
    assert (reward == reward[:, :, :1]).all()  # the team reward, the same for every robot
    assert reward.abs().sum() > 0  # the dense world changes its count
    done = rollout["next", "done"].squeeze(-1)
    assert done.shape == (5, 16)
    expected = torch.zeros(16, dtype=torch.bool, device=device)
    expected[[6, 13]] = True  # truncated at steps 7 and 14; the rollout resets and goes on
    assert torch.equal(done, expected.expand(5, 16))
    assert torch.equal(rollout["next", "truncated"], rollout["next", "done"])
    assert not rollout["next", "terminated"].any()
    fraction = rollout["next", "observed_fraction"]
    assert torch.equal(fraction, rollout["next", "count"].float() / 5)


def test_rollout_equals_stepping_the_simulator(device):
    # Across two truncations and their automatic resets: observations, rewards, counts.
    n_steps, max_steps = 25, 10
    actions = seeded_actions(n_steps, 4, 3).to(device)
    env = make_env(device=device, max_steps=max_steps)
    rollout = env.rollout(n_steps, policy=Replay(actions), break_when_any_done=False)

    sim = make_sim(device=device)
    situations = sim.reset()
    for t in range(n_steps):
        assert torch.equal(rollout["agents", "observation"][:, t], situations), t
        result = sim.step(actions[t])
        assert torch.equal(rollout["next", "agents", "observation"][:, t], result.situations), t
        assert torch.equal(rollout["next", "agents", "reward"][:, t, :, 0], result.reward[:, None].float().expand(4, 3))
        assert torch.equal(rollout["next", "count"][:, t, 0], result.count), t
        assert torch.equal(rollout["next", "observed_fraction"][:, t, 0], observed_fraction(result.observed)), t
        situations = sim.reset() if (t + 1) % max_steps == 0 else result.situations


def test_partial_reset_honours_the_reset_mask(device):
    env = make_env(n_envs=4, device=device, max_steps=6)
    policy = Replay(seeded_actions(20, 4, 3).to(device))
    first = env.rollout(3, policy=policy, auto_reset=False, tensordict=env.reset())
    last = first[:, -1]["next"].clone()
    mask = torch.tensor([[False], [True], [False], [True]], device=device)
    # As a collector calls it: the current tensordict with "_reset".
    out = env.reset(last.clone().set("_reset", mask))

    # The reset environments start their episode 1, as a full batch reset gives it...
    reference = make_sim(device=device)
    reference.reset()
    restarted = reference.reset()
    assert torch.equal(out["agents", "observation"][[1, 3]], restarted[[1, 3]])
    # ...the others keep their state (in the simulator too, not only in TorchRL's copy of the
    # input), and each environment counts its own steps.
    assert torch.equal(out["agents", "observation"][[0, 2]], last["agents", "observation"][[0, 2]])
    assert torch.equal(out["agents", "observation"], env.sim.situations())
    assert env.steps.tolist() == [3, 0, 3, 0]
    assert env.sim.env_episode.tolist() == [0, 1, 0, 1]
    assert not out["done"].any()

    # Environments 0 and 2 truncate 3 steps later, 1 and 3 six steps later.
    td = out.exclude("_reset")
    done_at = []
    for _ in range(6):
        td = env.step(policy(td))
        done_at.append(td["next", "done"].squeeze(-1).tolist())
        td = step_mdp(td)
    assert done_at[2] == [True, False, True, False]
    assert done_at[3:] == [[True, False, True, False]] * 2 + [[True] * 4]  # done until reset


def test_batch_independence(device):
    # Environments 0 and 1 of a batch of six follow the same trajectory as a batch of two,
    # across an automatic reset.
    actions = seeded_actions(12, 6, 3).to(device)
    big = make_env(n_envs=6, device=device, max_steps=5).rollout(12, policy=Replay(actions), break_when_any_done=False)
    small = make_env(n_envs=2, device=device, max_steps=5).rollout(
        12, policy=Replay(actions[:, :2]), break_when_any_done=False
    )
    assert (big[:2] == small).all()


def test_set_seed_gives_the_simulators_episode_zero(device):
    env = make_env(device=device, seed=1)
    env.rollout(3)
    env.set_seed(123)
    observation = env.reset()["agents", "observation"]
    assert torch.equal(observation, make_sim(device=device, seed=123).reset())
    assert env.sim.episode == 0 and env.steps.eq(0).all()

    # Same seed, same actions: the same rollout, whatever the constructor's seed or history.
    actions = seeded_actions(8, 4, 3).to(device)
    rollouts = []
    for constructor_seed in (1, 2):
        env = make_env(device=device, seed=constructor_seed)
        env.set_seed(5)
        rollouts.append(env.rollout(8, policy=Replay(actions)))
    assert (rollouts[0] == rollouts[1]).all()
    other = make_env(device=device)
    other.set_seed(6)
    assert not (other.rollout(8, policy=Replay(actions)) == rollouts[0]).all()


def test_a_pending_seed_waits_for_a_full_reset(device):
    env = make_env(device=device)
    current = env.reset()
    env.set_seed(9)
    partial = env.reset(current.set("_reset", torch.tensor([[True], [False], [False], [False]], device=device)))
    reference = make_sim(device=device)  # the constructor's seed 7, episode 1 for environment 0
    reference.reset()
    assert torch.equal(partial["agents", "observation"][0], reference.reset()[0])
    assert torch.equal(partial["agents", "observation"], env.sim.situations()) and env.sim.seed == 7
    out = env.reset(TensorDict({"_reset": torch.ones(4, 1, dtype=torch.bool, device=device)}, [4]))
    assert torch.equal(out["agents", "observation"], make_sim(device=device, seed=9).reset())
    assert env.sim.seed == 9 and env.sim.env_episode.tolist() == [0, 0, 0, 0]


def test_bad_max_steps_is_refused():
    with pytest.raises(ValueError, match="max_steps"):
        make_env(max_steps=0)


def test_core_never_imports_torchrl():
    code = """
        import sys
        import lazyq_torch, lazyq_torch.sim, lazyq_torch.envs
        lazyq_torch.envs.CMOMMTParallelEnv
        assert "torchrl" not in sys.modules and "tensordict" not in sys.modules, "imported by the core"
        """
    result = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_clear_import_error_without_torchrl():
    code = """
        import sys
        sys.modules["torchrl"] = None  # makes `import torchrl` fail as if not installed
        import lazyq_torch.envs
        try:
            lazyq_torch.envs.CMOMMTTorchRLEnv
        except ImportError as err:
            print(err)
        else:
            raise SystemExit("no ImportError")
        """
    result = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "pip install 'lazyq_torch[envs]'" in result.stdout
