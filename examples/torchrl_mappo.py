"""Multi-agent PPO (MAPPO) from TorchRL on the batched CMOMMT environment, against the paper's baselines.

This follows the structure of TorchRL's multi-agent PPO tutorial
(https://pytorch.org/rl/stable/tutorials/multiagent_ppo.html): a decentralised ``MultiAgentMLP``
policy with shared parameters and a ``TanhNormal`` head bounded by the action spec, a centralised
``MultiAgentMLP`` critic (MAPPO; ``--ippo`` makes it decentralised, IPPO), a synchronous collector
(``SyncDataCollector``, named ``Collector`` since TorchRL 0.15) over
:class:`lazyq_torch.envs.CMOMMTTorchRLEnv` (E environments stepped as one batch), GAE and
``ClipPPOLoss`` trained on minibatches of each collected batch.

Training reward: by default the team reward of the paper, ``sign(count_t - count_{t-1})`` given
to every robot (the environment's ``("agents", "reward")``); ``--reward observed_fraction``
trains on the fraction of targets observed after each step instead (the environment's
``observed_fraction``, the paper's measure per step), a dense reward.

Evaluation: the learned policy (its deterministic action, the mode of the TanhNormal), the random
policy and the center-of-gravity policy (:mod:`lazyq_torch.policies`, as configured in
``conf/policy``) each run through the project's one runner loop
(:func:`lazyq_torch.experiments.runner.rollout`) on the same environments of the same seed, so
they start from identical states. The score is the paper's objective measure, the mean fraction
of targets observed over steps 1..T (:mod:`lazyq_torch.sim.metrics`), per environment; the table
gives its mean and 95% interval over environments. The PNG shows the learning curves (the
deterministic policy evaluated so every ``eval_every`` iterations, and the stochastic policy's
training batches) against the baselines' levels, and the final evaluation.

Needs the optional extra: ``pip install 'lazyq_torch[envs]'`` (TorchRL). Run::

    python examples/torchrl_mappo.py                 # the full run (minutes on CPU)
    python examples/torchrl_mappo.py --quick         # a short pipeline check, not a result
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from tensordict.nn.distributions import NormalParamExtractor
from torch import nn
from torchrl.collectors import Collector  # TorchRL 0.15's name of SyncDataCollector
from torchrl.data.replay_buffers import ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.data.replay_buffers.storages import LazyTensorStorage
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from lazyq_torch.envs import CMOMMTTorchRLEnv
from lazyq_torch.experiments.runner import rollout
from lazyq_torch.policies import CenterOfGravityPolicy, Policy, RandomPolicy
from lazyq_torch.sim import CMOMMT


@dataclass(frozen=True)
class Config:
    """The run's settings (the command line's defaults)."""

    n_robots: int = 5
    n_targets: int = 10
    arena_radius: float = 3.0
    episode_steps: int = 100  # max_steps of the training environments
    n_envs: int = 60  # E, environments per collector batch
    n_iters: int = 40
    epochs: int = 10
    minibatch_size: int = 600
    lr: float = 3e-4
    max_grad_norm: float = 1.0
    clip_epsilon: float = 0.2
    gamma: float = 0.95
    lmbda: float = 0.9
    entropy_coef: float = 1e-3
    hidden: int = 128
    centralised_critic: bool = True  # MAPPO; False is IPPO

    @property
    def learner(self) -> str:
        return "MAPPO" if self.centralised_critic else "IPPO"

    reward: str = "team"  # or "observed_fraction"
    eval_envs: int = 50
    eval_steps: int = 200
    eval_seed: int = 1000
    eval_every: int = 5  # iterations between evaluations of the deterministic policy
    seed: int = 0

    @property
    def frames_per_batch(self) -> int:
        return self.n_envs * self.episode_steps


QUICK = dict(n_envs=40, n_iters=10, epochs=5, minibatch_size=500, eval_envs=20, eval_steps=100, eval_every=2)
"""``--quick``: a short pipeline check (few iterations)."""


def world(config: Config) -> dict:
    return dict(n_robots=config.n_robots, n_targets=config.n_targets, arena_radius=config.arena_radius)


def make_modules(env: CMOMMTTorchRLEnv, config: Config) -> tuple[ProbabilisticActor, TensorDictModule]:
    """The tutorial's policy (shared decentralised MLP -> TanhNormal in the action box) and critic."""
    observation_dim = env.observation_spec["agents", "observation"].shape[-1]
    action_spec = env.full_action_spec_unbatched[env.action_key]
    policy_net = nn.Sequential(
        MultiAgentMLP(
            n_agent_inputs=observation_dim,
            n_agent_outputs=2 * action_spec.shape[-1],
            n_agents=env.n_agents,
            centralised=False,
            share_params=True,
            device=env.device,
            depth=2,
            num_cells=config.hidden,
            activation_class=nn.Tanh,
        ),
        NormalParamExtractor(),  # (loc, scale) of each action component
    )
    policy = ProbabilisticActor(
        module=TensorDictModule(
            policy_net, in_keys=[("agents", "observation")], out_keys=[("agents", "loc"), ("agents", "scale")]
        ),
        spec=env.full_action_spec_unbatched,
        in_keys=[("agents", "loc"), ("agents", "scale")],
        out_keys=[env.action_key],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=True,
    )
    critic_net = MultiAgentMLP(
        n_agent_inputs=observation_dim,
        n_agent_outputs=1,
        n_agents=env.n_agents,
        centralised=config.centralised_critic,
        share_params=True,
        device=env.device,
        depth=2,
        num_cells=config.hidden,
        activation_class=nn.Tanh,
    )
    critic = TensorDictModule(critic_net, in_keys=[("agents", "observation")], out_keys=[("agents", "state_value")])
    return policy, critic


@dataclass
class Curve:
    """Learning curves: the mean fraction of targets observed in each collected batch (the
    stochastic policy on the training episodes) and in periodic evaluations of the deterministic
    policy (:func:`evaluate`, the baselines' seeds), against environment steps collected."""

    frames: list[int]
    train: list[float]
    eval_frames: list[int]
    eval: list[float]


def train(config: Config, log: bool = True) -> tuple[ProbabilisticActor, Curve]:
    """MAPPO as in TorchRL's tutorial; returns the policy and its learning curves."""
    torch.manual_seed(config.seed)
    env = CMOMMTTorchRLEnv(n_envs=config.n_envs, max_steps=config.episode_steps, seed=config.seed, **world(config))
    policy, critic = make_modules(env, config)
    collector = Collector(
        env,
        policy,
        frames_per_batch=config.frames_per_batch,
        total_frames=config.frames_per_batch * config.n_iters,
        auto_register_policy_transforms=False,  # a feed-forward policy: no recurrent state to track
    )
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(config.frames_per_batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=config.minibatch_size,
    )
    loss_module = ClipPPOLoss(
        actor_network=policy,
        critic_network=critic,
        clip_epsilon=config.clip_epsilon,
        entropy_coeff=config.entropy_coef,
        normalize_advantage=False,
    )
    loss_module.set_keys(
        reward=env.reward_key,
        action=env.action_key,
        value=("agents", "state_value"),
        done=("agents", "done"),
        terminated=("agents", "terminated"),
    )
    loss_module.make_value_estimator(ValueEstimators.GAE, gamma=config.gamma, lmbda=config.lmbda)
    optimiser = torch.optim.Adam(loss_module.parameters(), config.lr)

    # The untrained policy first (frame 0): where learning starts from.
    curve = Curve([], [], [0], [float(evaluate({"learned": LearnedPolicy(policy)}, config)["learned"].mean())])
    start = time.perf_counter()
    for iteration, batch in enumerate(collector):
        # The loss reads per-agent done flags, as the tutorial does with VMAS: expand the
        # environment's (E, 1) flags to the reward's (E, R, 1).
        agent_shape = batch.get_item_shape(("next", env.reward_key))
        for key in ("done", "terminated"):
            batch.set(("next", "agents", key), batch.get(("next", key)).unsqueeze(-1).expand(agent_shape))
        fraction = batch.get(("next", "observed_fraction"))
        if config.reward == "observed_fraction":
            batch.set(("next", *env.reward_key), fraction.unsqueeze(-1).expand(agent_shape).clone())
        with torch.no_grad():
            loss_module.value_estimator(
                batch, params=loss_module.critic_network_params, target_params=loss_module.target_critic_network_params
            )
        buffer.extend(batch.reshape(-1))
        for _ in range(config.epochs):
            for _ in range(config.frames_per_batch // config.minibatch_size):
                losses = loss_module(buffer.sample())
                loss = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                loss.backward()
                torch.nn.utils.clip_grad_norm_(loss_module.parameters(), config.max_grad_norm)
                optimiser.step()
                optimiser.zero_grad()
        collector.update_policy_weights_()
        frames = (iteration + 1) * config.frames_per_batch
        curve.frames.append(frames)
        curve.train.append(float(fraction.mean()))
        message = (
            f"iteration {iteration + 1:3d}/{config.n_iters}  observed fraction {curve.train[-1]:.3f}  "
            f"training reward/step {float(batch.get(('next', *env.reward_key)).mean()):+.4f}"
        )
        if (iteration + 1) % config.eval_every == 0 or iteration + 1 == config.n_iters:
            curve.eval_frames.append(frames)
            curve.eval.append(float(evaluate({"learned": LearnedPolicy(policy)}, config)["learned"].mean()))
            message += f"  evaluation {curve.eval[-1]:.3f}"
        if log:
            print(f"{message}  {time.perf_counter() - start:6.1f} s", flush=True)
    collector.shutdown()
    return policy, curve


class LearnedPolicy(Policy):
    """A trained TorchRL actor as a project :class:`~lazyq_torch.policies.Policy`: its
    deterministic action (the TanhNormal's mode) for situations (E, R, D)."""

    def __init__(self, actor: ProbabilisticActor) -> None:
        self.actor = actor

    def act(self, situations: torch.Tensor, sim: Optional[CMOMMT] = None) -> torch.Tensor:
        tensordict = TensorDict({("agents", "observation"): situations}, batch_size=situations.shape[:1])
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.actor(tensordict).get(("agents", "action"))


def evaluate(policies: dict[str, Policy], config: Config) -> dict[str, torch.Tensor]:
    """Performance (E,) of each policy on the same ``eval_envs`` environments of ``eval_seed``."""
    results = {}
    for name, policy in policies.items():
        sim = CMOMMT(n_envs=config.eval_envs, seed=config.eval_seed, **world(config))
        results[name] = rollout(sim, policy, config.eval_steps, seed=config.eval_seed).performance
    return results


def summary(performance: torch.Tensor) -> tuple[float, float]:
    """Mean and half-width of the normal 95% interval over environments."""
    values = performance.double()
    return float(values.mean()), 1.96 * float(values.std()) / math.sqrt(values.numel())


def plot(curve: Curve, results: dict[str, torch.Tensor], config: Config, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    styles = {  # colour and line style both differ, so the series read apart in grey too
        config.learner: dict(color="tab:blue", linestyle="-", marker="o", hatch=""),
        "random": dict(color="tab:gray", linestyle=":", marker="s", hatch="//"),
        "center of gravity": dict(color="tab:orange", linestyle="--", marker="^", hatch="\\\\"),
    }
    figure = Figure(figsize=(10, 4))
    FigureCanvasAgg(figure)
    left, right = figure.subplots(1, 2, gridspec_kw=dict(width_ratios=(2, 1)))
    mappo = styles[config.learner]
    left.plot(
        curve.eval_frames,
        curve.eval,
        color=mappo["color"],
        linestyle=mappo["linestyle"],
        marker=mappo["marker"],
        label=f"{config.learner} (evaluation, deterministic)",
    )
    left.plot(
        curve.frames,
        curve.train,
        color="tab:purple",
        linestyle="-.",
        marker="x",
        markersize=3,
        linewidth=0.8,
        label=f"{config.learner} (training batches, stochastic)",
    )
    for name in ("random", "center of gravity"):
        mean, _ = summary(results[name])
        left.axhline(
            mean, color=styles[name]["color"], linestyle=styles[name]["linestyle"], label=f"{name} (evaluation)"
        )
    left.set_xlabel("environment steps collected")
    left.set_ylabel("mean fraction of targets observed")
    left.set_title(f"learning ({config.n_envs} envs x {config.episode_steps}-step episodes per batch)", fontsize=10)
    left.legend(fontsize=8, loc="lower right")
    names = list(results)
    for x, name in enumerate(names):
        mean, half = summary(results[name])
        right.bar(
            x,
            mean,
            yerr=half,
            capsize=4,
            color=styles[name]["color"],
            hatch=styles[name]["hatch"],
            edgecolor="black",
            label=name,
        )
    right.set_xticks(range(len(names)), names, fontsize=8)
    right.set_ylabel("mean fraction of targets observed")
    right.set_title(
        f"final evaluation ({config.eval_envs} envs x {config.eval_steps} steps)\nmean and 95% interval", fontsize=10
    )
    top = min(1.0, 0.1 + max(max(curve.train + curve.eval), *(float(p.max()) for p in results.values())))
    for axes in (left, right):  # one scale, so the two panels compare
        axes.set_ylim(0.0, top)
    figure.suptitle(
        f"CMOMMT, R={config.n_robots} robots, M={config.n_targets} targets, "
        f"arena radius {config.arena_radius}, reward: {config.reward}",
        fontsize=10,
    )
    figure.tight_layout()
    figure.savefig(path, dpi=110)


def main(argv: Optional[list[str]] = None) -> dict[str, torch.Tensor]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a pipeline check (a few iterations), not a result")
    parser.add_argument("--iters", type=int, help=f"collector batches (default {Config.n_iters})")
    parser.add_argument("--envs", type=int, help=f"environments per batch (default {Config.n_envs})")
    parser.add_argument("--reward", choices=("team", "observed_fraction"), default=Config.reward)
    parser.add_argument("--ippo", action="store_true", help="decentralised critic (IPPO) instead of MAPPO's")
    parser.add_argument("--seed", type=int, default=Config.seed)
    parser.add_argument("--out", type=Path, default=Path("torchrl_mappo.png"), help="the PNG to write")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: small ops, shared cores)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    config = replace(Config(), **QUICK) if args.quick else Config()
    overrides = dict(n_iters=args.iters, n_envs=args.envs)
    config = replace(
        config,
        reward=args.reward,
        centralised_critic=not args.ippo,
        seed=args.seed,
        **{key: value for key, value in overrides.items() if value is not None},
    )
    start = time.perf_counter()
    actor, curve = train(config)
    train_seconds = time.perf_counter() - start
    results = evaluate(
        {
            config.learner: LearnedPolicy(actor),
            "random": RandomPolicy(p_change=0.05),
            "center of gravity": CenterOfGravityPolicy(wander_p_change=0.05),
        },
        config,
    )
    print(
        f"\ntrained {config.n_iters} x {config.frames_per_batch} environment steps in {train_seconds:.1f} s; "
        f"evaluation: {config.eval_envs} environments of seed {config.eval_seed}, {config.eval_steps} steps"
    )
    print(f"{'policy':<20} {'mean observed':>14} {'95% CI':>18}")
    for name, performance in results.items():
        mean, half = summary(performance)
        print(f"{name:<20} {mean:>14.4f}   [{mean - half:.4f}, {mean + half:.4f}]")
    plot(curve, results, config, args.out)
    print(f"wrote {args.out}")
    return results


if __name__ == "__main__":
    main()
