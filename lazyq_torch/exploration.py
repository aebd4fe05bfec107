"""Exploration: a lazy memory collected by running a policy in a simulator (docs/design.md §3).

:func:`explore` is also importable as ``lazyq_torch.memory.explore``.
"""

from __future__ import annotations

from typing import Mapping, Optional

import torch

from lazyq_torch.memory import LazyMemory, jsonable

__all__ = ["explore"]


def explore(sim, policy, n_steps: int, situation_dim: Optional[int] = None, progress: bool = False) -> LazyMemory:
    """Build a lazy memory by running ``policy`` in ``sim`` for ``n_steps`` (docs/design.md §3).

    ``explore`` starts a fresh episode: it calls ``situations = sim.reset()`` (with the
    simulator's own seed) once, then each step ``actions = policy.act(situations, sim)`` and
    ``result = sim.step(actions)``. For every env e and robot r it records the situation before
    the step, the action (normalised, clipped to [-1, 1] x [0, 1]), ``result.situations``, the
    team reward ``result.reward[e]`` as the utility of every robot of the team (the global
    reward: the "distribution" problem) and the count ``result.count[e]``. Entries are flattened
    in (step, env, robot) order into buffers preallocated on ``sim.device``.

    Args:
        sim: a ``CMOMMT``-like simulator (E envs, R robots, situations (E, R, D_sim)).
        policy: anything with ``act(situations (E, R, D_sim), sim) -> actions (E, R, 2)``.
        n_steps: T >= 1, the number of steps.
        situation_dim: keep only the first d components (16: the targets ring); None keeps D_sim.
        progress: show a tqdm progress bar.

    Returns:
        LazyMemory with N = T * E * R entries, situations (N, D), D = situation_dim or D_sim, and
        metadata ``{"n_sectors", "situation_dim", "n_entries", "sensor_range" (list of R),
        "robot_max_speed" (list of R), "exploration": {"n_steps", "n_envs", "n_robots",
        "n_targets", "arena_radius", "static_targets", "seed", "policy", "sim"}}``.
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
    return LazyMemory(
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
