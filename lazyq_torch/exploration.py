"""Exploration: the simulator loop that collects a lazy memory (docs/design.md §3).

:func:`collect` runs a policy in a simulator and returns the memory's fields;
:func:`lazyq_torch.memory.explore` makes them a :class:`~lazyq_torch.memory.LazyMemory`.
"""

from __future__ import annotations

from typing import Mapping, Optional

import torch

from lazyq_torch.memory_file import jsonable

__all__ = ["collect"]


def collect(sim, policy, n_steps: int, situation_dim: Optional[int] = None, progress: bool = False) -> dict:
    """The fields of the memory that :func:`lazyq_torch.memory.explore` builds (see there).

    Returns:
        ``{"situations", "actions", "next_situations", "utilities", "counts", "metadata"}``, the
        keyword arguments of :class:`~lazyq_torch.memory.LazyMemory`, on ``sim.device``.
    """
    if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
        raise ValueError(f"n_steps must be a positive int, got {n_steps!r}")
    situations = torch.as_tensor(sim.reset())
    device = torch.device(getattr(sim, "device", situations.device))
    situations = situations.to(device=device, dtype=torch.float32)
    if situations.ndim != 3:
        raise ValueError(f"sim.reset() must return situations (E, R, D), got {tuple(situations.shape)}")
    n_envs, n_robots, full_dim = situations.shape
    dim = full_dim if situation_dim is None else situation_dim
    if isinstance(dim, bool) or not isinstance(dim, int) or not 1 <= dim <= full_dim:
        raise ValueError(f"situation_dim must be an int in [1, {full_dim}] or None, got {situation_dim!r}")

    shape = (n_steps, n_envs, n_robots)
    buffer_situations = torch.empty(*shape, dim, dtype=torch.float32, device=device)
    buffer_next = torch.empty(*shape, dim, dtype=torch.float32, device=device)
    buffer_actions = torch.empty(*shape, 2, dtype=torch.float32, device=device)
    buffer_utilities = torch.empty(*shape, dtype=torch.int8, device=device)
    buffer_counts = torch.empty(*shape, dtype=torch.int16, device=device)
    low = torch.tensor([-1.0, 0.0], device=device)
    high = torch.tensor([1.0, 1.0], device=device)

    steps = range(n_steps)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc="explore", unit="step", leave=False)
    for t in steps:
        actions = torch.as_tensor(policy.act(situations, sim)).to(device=device, dtype=torch.float32)
        if tuple(actions.shape) != (n_envs, n_robots, 2):
            raise ValueError(
                f"policy.act must return actions (E, R, 2) = {(n_envs, n_robots, 2)}, got {tuple(actions.shape)}"
            )
        actions = torch.clamp(actions, low, high)
        result = sim.step(actions)
        next_situations = torch.as_tensor(result.situations).to(device=device, dtype=torch.float32)
        buffer_situations[t] = situations[..., :dim]
        buffer_actions[t] = actions
        buffer_next[t] = next_situations[..., :dim]
        # The team reward goes to every robot of the team (docs/design.md §3).
        buffer_utilities[t] = torch.as_tensor(result.reward).to(device)[:, None].to(torch.int8)
        buffer_counts[t] = torch.as_tensor(result.count).to(device)[:, None].to(torch.int16)
        situations = next_situations

    n = n_steps * n_envs * n_robots
    return dict(
        situations=buffer_situations.reshape(n, dim),
        actions=buffer_actions.reshape(n, 2),
        next_situations=buffer_next.reshape(n, dim),
        utilities=buffer_utilities.reshape(n),
        counts=buffer_counts.reshape(n),
        metadata=_exploration_metadata(sim, policy, n_steps, n_envs, n_robots, dim),
    )


def _exploration_metadata(sim, policy, n_steps: int, n_envs: int, n_robots: int, dim: int) -> dict:
    def per_robot(value):
        if value is None:
            return None
        value = jsonable(value)
        return value if isinstance(value, list) else [value] * n_robots

    def plain(value):
        # Per-env tensors (E,) whose values are all equal collapse to one number.
        value = jsonable(value)
        if isinstance(value, list) and value and all(v == value[0] for v in value):
            return value[0]
        return value

    sim_config = None
    if callable(getattr(sim, "config", None)):
        try:
            sim_config = jsonable(sim.config())
        except Exception:  # the config is informative only
            sim_config = None
    policy_config = getattr(policy, "config", None)
    if callable(policy_config):
        try:
            policy_config = policy_config()
        except Exception:
            policy_config = None
    policy_info = {"class": type(policy).__name__, "repr": repr(policy)}
    if isinstance(policy_config, Mapping):
        policy_info["config"] = jsonable(policy_config)
    elif hasattr(policy, "p_change"):
        policy_info["config"] = {"p_change": jsonable(policy.p_change)}
    n_sectors = getattr(sim, "n_sectors", None)
    return {
        "n_sectors": None if n_sectors is None else int(n_sectors),
        "situation_dim": dim,
        "sensor_range": per_robot(getattr(sim, "sensor_range", None)),
        "robot_max_speed": per_robot(getattr(sim, "robot_max_speed", None)),
        "exploration": {
            "n_steps": n_steps,
            "n_envs": int(getattr(sim, "n_envs", n_envs)),
            "n_robots": int(getattr(sim, "n_robots", n_robots)),
            "n_targets": jsonable(getattr(sim, "n_targets", None)),
            "arena_radius": plain(getattr(sim, "arena_radius", None)),
            "static_targets": jsonable(getattr(sim, "static_targets", None)),
            "seed": jsonable(getattr(sim, "seed", None)),
            "policy": policy_info,
            "sim": sim_config,
        },
    }
