"""A-CMOMMT (Parker & Touzet 2000) as far as a robot that only senses can run it (docs/design.md §6, §9).

The move direction is a weighted sum of force vectors: attractive/repulsive unit vectors to
sensed targets with the piecewise-linear magnitude of A-CMOMMT's local control, and repulsive
unit vectors from sensed robots. A target that a sensed robot is nearer to gets a low weight,
so only the nearest robot follows it (the "high-level" part that, without communication,
is all a robot can estimate). With nothing sensed the robot wanders.
"""

from __future__ import annotations

import math
from typing import Optional

import torch

from lazyq_torch.checks import check_device
from lazyq_torch.policies import baseline_kernels
from lazyq_torch.policies.base import Policy, heading_action
from lazyq_torch.policies.random import wandering
from lazyq_torch.sim.cmommt import CMOMMT, STREAM_POLICY_BASE


def target_force(x: torch.Tensor, repel_until: float, full_from: float) -> torch.Tensor:
    """Magnitude of a target's force at distance ``x`` (in sensor ranges, so 1 = range).

    -1 at 0 rising linearly to 0 at ``repel_until``, then to 1 at ``full_from``, 1 up to the
    range, 0 beyond.
    """
    near = -1.0 + x / repel_until
    rising = (x - repel_until) / (full_from - repel_until)
    force = torch.where(x < repel_until, near, torch.where(x < full_from, rising, torch.ones_like(x)))
    return torch.where(x <= 1.0, force, torch.zeros_like(x))


def robot_force(x: torch.Tensor, full_until: float, zero_at: float) -> torch.Tensor:
    """Magnitude of a robot's (repulsive) force at distance ``x`` in sensor ranges.

    -1 up to ``full_until``, rising linearly to 0 at ``zero_at``.
    """
    rising = -1.0 + (x - full_until) / (zero_at - full_until)
    force = torch.where(x <= full_until, -torch.ones_like(x), rising)
    return force.clamp(max=0.0)


class ACMOMMTPolicy(Policy):
    """Force-vector A-CMOMMT without communication.

    Args:
        target_repel_until: targets nearer than this fraction of the range repel (0.4).
        target_full_from: attraction reaches 1 at this fraction of the range (0.64).
        robot_full_until: robot repulsion is -1 up to this fraction of the range (1.0).
        robot_zero_at: robot repulsion would reach 0 at this fraction of the range (1.6); only
            sensed robots (within range) push, so with the defaults every sensed robot pushes -1.
        robot_weight: weight of the robots' repulsion relative to the targets' forces.
        shared_target_weight: weight of a target that a sensed robot is nearer to.
        wander_p_change: re-draw probability of the wandering random policy.
    """

    requires_sim = True

    def __init__(
        self,
        target_repel_until: float = 0.4,
        target_full_from: float = 0.64,
        robot_full_until: float = 1.0,
        robot_zero_at: float = 1.6,
        robot_weight: float = 1.0,
        shared_target_weight: float = 0.1,
        wander_p_change: float = 0.05,
    ) -> None:
        for name, value in (("target_repel_until", target_repel_until), ("target_full_from", target_full_from)):
            if not (0.0 < value <= 1.0):
                raise ValueError(f"{name} must be in (0, 1] (a fraction of the sensor range), got {value}")
        if not target_repel_until < target_full_from:
            raise ValueError(f"target_repel_until={target_repel_until} must be < target_full_from={target_full_from}")
        if not (0.0 <= robot_full_until):
            raise ValueError(f"robot_full_until must be >= 0, got {robot_full_until}")
        if not robot_full_until < robot_zero_at:
            raise ValueError(f"robot_zero_at={robot_zero_at} must be > robot_full_until={robot_full_until}")
        if not (robot_weight >= 0 and math.isfinite(robot_weight)):
            raise ValueError(f"robot_weight must be a finite number >= 0, got {robot_weight}")
        if not (0.0 <= shared_target_weight <= 1.0):
            raise ValueError(f"shared_target_weight must be in [0, 1], got {shared_target_weight}")
        self.target_repel_until = float(target_repel_until)
        self.target_full_from = float(target_full_from)
        self.robot_full_until = float(robot_full_until)
        self.robot_zero_at = float(robot_zero_at)
        self.robot_weight = float(robot_weight)
        self.shared_target_weight = float(shared_target_weight)
        self.wander = wandering(wander_p_change, STREAM_POLICY_BASE + 2)
        self._kernel_params: tuple[tuple, Optional[torch.Tensor]] = ((), None)

    def __repr__(self) -> str:
        return "ACMOMMTPolicy()"

    def reset(self) -> None:
        self.wander.reset()

    def act(self, situations: torch.Tensor, sim: Optional[CMOMMT] = None) -> torch.Tensor:
        """Args: situations (E, R, D) (unused), sim. Returns: actions (E, R, 2).

        On CPU the compiled kernel decides (``policies/csrc/baselines.c``: each robot checks only
        the robots it senses, no (E, R, R, M) tensor), with the actions of :meth:`act_torch` bit
        for bit; elsewhere, or without the kernels, :meth:`act_torch`.
        """
        sim = self._require_sim(sim)
        check_device(situations, "situations")
        lib = baseline_kernels.usable(situations, sim)
        if lib is not None:
            return baseline_kernels.acmommt(lib, situations, sim, self.wander, self._params_for_kernel())
        wander = self.wander.act(situations, sim)
        return self._decide_torch(sim, wander)

    def _params_for_kernel(self) -> torch.Tensor:
        """(7,) the Python floats of the torch formulas (their differences as Python computes
        them) as the float32 values torch's ops use, rebuilt when an attribute changed."""
        values = (
            self.target_repel_until,
            self.target_full_from,
            self.target_full_from - self.target_repel_until,
            self.robot_full_until,
            self.robot_zero_at - self.robot_full_until,
            self.robot_weight,
            self.shared_target_weight,
        )
        if self._kernel_params[0] != values:
            self._kernel_params = (values, torch.tensor(values, dtype=torch.float32))
        return self._kernel_params[1]

    def act_torch(self, situations: torch.Tensor, sim: Optional[CMOMMT] = None) -> torch.Tensor:
        """:meth:`act` in torch ops on any device: the reference of the compiled path."""
        sim = self._require_sim(sim)
        return self._decide_torch(sim, self.wander.act(situations, sim))

    def _decide_torch(self, sim: CMOMMT, wander: torch.Tensor) -> torch.Tensor:
        sensor_range = sim.sensor_range[None, :, None]
        t_off, t_dist, t_sensed = sim.target_offsets()  # (E, R, M, ...)
        r_off, r_dist, r_sensed = sim.robot_offsets()  # (E, R, R, ...)

        # A target is shared when a robot that the observer senses is nearer to it:
        # shared[e, i, j] = any_l sensed[e, i, l] and dist[e, l, j] < dist[e, i, j].
        nearer = t_dist[:, None, :, :] < t_dist[:, :, None, :]  # (E, i, l, M)
        shared = (nearer & r_sensed[..., None]).any(dim=2)
        weight = torch.where(shared, torch.full_like(t_dist, self.shared_target_weight), torch.ones_like(t_dist))
        magnitude = target_force(t_dist / sensor_range, self.target_repel_until, self.target_full_from)
        magnitude = torch.where(t_sensed, weight * magnitude, torch.zeros_like(magnitude))
        t_unit = t_off / t_dist.clamp_min(1e-9)[..., None]
        force = (magnitude[..., None] * t_unit).sum(-2)

        r_magnitude = robot_force(r_dist / sensor_range, self.robot_full_until, self.robot_zero_at)
        r_magnitude = torch.where(r_sensed, r_magnitude, torch.zeros_like(r_magnitude))
        r_unit = r_off / r_dist.clamp_min(1e-9)[..., None]
        force = force + self.robot_weight * (r_magnitude[..., None] * r_unit).sum(-2)

        strength = torch.linalg.vector_norm(force, dim=-1)
        action = heading_action(force, sim.robot_heading, strength)
        nothing_sensed = ~(t_sensed.any(-1) | r_sensed.any(-1))
        return torch.where(nothing_sensed[..., None], wander, action)
