"""The one runner loop for every policy and experiment (docs/design.md §6)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import torch

from lazyq_torch.policies.base import Policy
from lazyq_torch.sim.cmommt import CMOMMT
from lazyq_torch.sim.metrics import observed_fraction


@dataclass
class Rollout:
    """Per-step records of one batched episode.

    Attributes:
        observed_fraction: (T, E) float32, fraction of targets observed at steps 1..T.
        count: (T, E) int64, observed targets per step.
        reward: (T, E) int64, team reward per step.
        robot_pos: (T + 1, E, R, 2) positions from the reset on, or None when not recorded.
        target_pos: (T + 1, E, M, 2) or None.
        seconds: wall time of the loop.
    """

    observed_fraction: torch.Tensor
    count: torch.Tensor
    reward: torch.Tensor
    robot_pos: Optional[torch.Tensor]
    target_pos: Optional[torch.Tensor]
    seconds: float

    @property
    def performance(self) -> torch.Tensor:
        """(E,) the paper's objective measure: mean over steps and targets of "observed"."""
        return self.observed_fraction.mean(0)

    @property
    def n_steps(self) -> int:
        return self.observed_fraction.shape[0]


def rollout(
    sim: CMOMMT,
    policy: Policy,
    n_steps: int,
    *,
    seed: Optional[int] = None,
    record_trajectories: bool = False,
    progress: bool = False,
    desc: str = "rollout",
) -> Rollout:
    """Reset ``sim`` and run ``policy`` for ``n_steps`` steps in every environment.

    Args:
        sim: the batched world (E environments).
        policy: any :class:`~lazyq_torch.policies.base.Policy`.
        n_steps: T >= 1.
        seed: reseed the simulator first (``None`` continues with its next episode).
        record_trajectories: keep robot and target positions of every step.
        progress: show a progress bar.
        desc: progress bar label.
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    from tqdm.auto import tqdm

    E, device = sim.n_envs, sim.device
    fraction = torch.empty(n_steps, E, device=device)
    count = torch.empty(n_steps, E, dtype=torch.int64, device=device)
    reward = torch.empty(n_steps, E, dtype=torch.int64, device=device)
    robot_pos = target_pos = None
    policy.reset()
    situations = sim.reset(seed)
    if record_trajectories:
        robot_pos = torch.empty(n_steps + 1, *sim.robot_pos.shape, device=device)
        target_pos = torch.empty(n_steps + 1, *sim.target_pos.shape, device=device)
        robot_pos[0], target_pos[0] = sim.robot_pos, sim.target_pos
    start = time.perf_counter()
    for t in tqdm(range(n_steps), desc=desc, disable=not progress, leave=False):
        result = sim.step(policy.act(situations, sim))
        situations = result.situations
        fraction[t] = observed_fraction(result.observed)
        count[t] = result.count
        reward[t] = result.reward
        if record_trajectories:
            robot_pos[t + 1], target_pos[t + 1] = sim.robot_pos, sim.target_pos
    return Rollout(fraction, count, reward, robot_pos, target_pos, time.perf_counter() - start)
