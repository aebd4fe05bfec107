"""The random exploration policy of docs/design.md §3 (paper sections 4 and 6.2)."""

from __future__ import annotations

from typing import Optional

import torch

from lazyq_torch.checks import check_device
from lazyq_torch.policies.base import Policy
from lazyq_torch.sim.cmommt import CMOMMT, STREAM_POLICY_BASE


class RandomPolicy(Policy):
    """Held random action, re-drawn with probability ``p_change`` each step.

    A new action is uniform: rotation / pi in [-max_rotation, max_rotation], forward / max speed
    in [0, 1]. With ``p_change = 0.05`` a robot follows circle arcs for about 20 steps (the
    paper's Fig. 9 exploration); with ``p_change = 1`` it re-draws every step (Fig. 11's
    exploration).

    Args:
        p_change: probability of drawing a new action, in [0, 1].
        max_rotation: the rotation range as a fraction of pi, in [0, 1] (the paper gives none:
            "the robot actions are rotation and forward move distance"); 1 draws rotations in
            [-pi, pi] (tight circles when held), smaller values give wider arcs.
        stream: random stream id of the simulator's counter-based generator; two policies
            acting in one simulator (e.g. a wander fallback) use different streams.
        seed: seed of the fallback ``torch.Generator`` used when no simulator is passed.

    With a simulator, draws come from ``sim.agent_uniform`` and are batch-independent like the
    world's own; without one, from a seeded ``torch.Generator``. Every robot draws afresh at the
    first step of an episode: after a full reset (``sim.t == 0``) and, in the environments it
    selected, after a masked one (:meth:`new_episodes`).
    """

    def __init__(
        self, p_change: float = 1.0, stream: int = STREAM_POLICY_BASE, seed: int = 0, max_rotation: float = 1.0
    ) -> None:
        if not (0.0 <= p_change <= 1.0):
            raise ValueError(f"p_change must be in [0, 1], got {p_change}")
        if not (0.0 <= max_rotation <= 1.0):
            raise ValueError(f"max_rotation must be in [0, 1] (a fraction of pi), got {max_rotation}")
        self.p_change = float(p_change)
        self.max_rotation = float(max_rotation)
        self.stream = int(stream)
        self.seed = int(seed)
        self._held: Optional[torch.Tensor] = None
        self._episodes: Optional[torch.Tensor] = None  # sim.env_episode when _held was set
        self._generator: Optional[torch.Generator] = None

    def __repr__(self) -> str:
        if self.max_rotation != 1.0:
            return f"RandomPolicy(p_change={self.p_change}, max_rotation={self.max_rotation})"
        return f"RandomPolicy(p_change={self.p_change})"

    def reset(self) -> None:
        self._held = self._episodes = None

    def _hold(self, actions: torch.Tensor, sim: Optional[CMOMMT]) -> None:
        """Hold ``actions``, drawn in the episodes ``sim.env_episode`` (None without a simulator)."""
        self._held = actions
        self._episodes = None if sim is None else sim.env_episode

    def new_episodes(self, sim: Optional[CMOMMT]) -> Optional[torch.Tensor]:
        """(E, R) bool: the robots of the environments that started an episode since the held
        actions were drawn (a masked reset, :meth:`CMOMMT.reset` with ``mask``), which draw
        afresh at this step; None when there are none.

        The simulator replaces ``env_episode`` on every reset, so the usual step costs one
        identity test.
        """
        episodes = self._episodes
        if sim is None or episodes is None or episodes is sim.env_episode or self._held is None:
            return None
        if episodes.shape != sim.env_episode.shape or self._held.shape[:2] != (sim.n_envs, sim.n_robots):
            return None
        changed = episodes != sim.env_episode
        if not bool(changed.any()):
            self._episodes = sim.env_episode
            return None
        return changed[:, None].expand(sim.n_envs, sim.n_robots)

    def _draws(self, shape: torch.Size, device: torch.device, sim: Optional[CMOMMT]) -> torch.Tensor:
        if sim is not None and tuple(shape) == (sim.n_envs, sim.n_robots):
            return sim.agent_uniform(self.stream, 3)
        if self._generator is None or self._generator.device != device:
            self._generator = torch.Generator(device=device).manual_seed(self.seed)
        return torch.rand((*shape, 3), generator=self._generator, device=device)

    def act(self, situations: torch.Tensor, sim: Optional[CMOMMT] = None) -> torch.Tensor:
        """Args: situations (..., D). Returns: actions (..., 2)."""
        check_device(situations, "situations")
        shape = situations.shape[:-1]
        draws = self._draws(shape, situations.device, sim)
        rotation = 2.0 * draws[..., 0] - 1.0
        if self.max_rotation != 1.0:  # (the default keeps the draws bit for bit)
            rotation = rotation * self.max_rotation
        fresh = torch.stack((rotation, draws[..., 1]), dim=-1)
        restart = self._held is None or self._held.shape != fresh.shape or (sim is not None and sim.t == 0)
        if restart:
            held = fresh
        else:
            change = draws[..., 2] < self.p_change
            started = self.new_episodes(sim)
            if started is not None:
                change = change | started
            held = torch.where(change[..., None], fresh, self._held)
        self._hold(held, sim)
        return held


def wandering(wander_p_change: float, stream: int) -> RandomPolicy:
    """The wandering fallback of a hand-written policy: a :class:`RandomPolicy` on its own stream,
    whose range error names ``wander_p_change`` (the argument of the policy that wanders)."""
    try:
        return RandomPolicy(p_change=wander_p_change, stream=stream)
    except ValueError as err:
        raise ValueError(f"wander_{err}") from None
