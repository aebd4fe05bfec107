"""The paper's "user-defined non-cooperative" policy (Fig. 6, Fig. 9)."""

from __future__ import annotations

from typing import Optional

import torch

from lazyq_torch.checks import check_device
from lazyq_torch.policies import baseline_kernels
from lazyq_torch.policies.base import Policy, heading_action
from lazyq_torch.policies.random import wandering
from lazyq_torch.sim.cmommt import CMOMMT, STREAM_POLICY_BASE


class CenterOfGravityPolicy(Policy):
    """Go to the geographical centre of the sensed targets; wander when none is sensed.

    Ignores the other robots (no awareness). The robot turns towards the centroid of the
    targets within its sensor range and, with ``approach="centroid"``, moves at most the
    distance to it (so it settles on the centroid instead of overshooting); with
    ``approach="full_speed"`` it moves at its full speed towards it (overshooting and coming
    back). Wandering is a :class:`RandomPolicy` with ``wander_p_change``.

    Args:
        wander_p_change: re-draw probability of the wandering random policy.
        approach: ``"centroid"`` (forward = distance to the centroid / max speed, at most 1) or
            ``"full_speed"`` (forward = 1) while it senses a target.
    """

    APPROACHES = ("centroid", "full_speed")

    requires_sim = True

    def __init__(self, wander_p_change: float = 0.05, approach: str = "centroid") -> None:
        if approach not in self.APPROACHES:
            raise ValueError(f"approach must be one of {self.APPROACHES}, got {approach!r}")
        self.wander = wandering(wander_p_change, STREAM_POLICY_BASE + 1)
        self.approach = str(approach)

    def __repr__(self) -> str:
        if self.approach != "centroid":
            return f"CenterOfGravityPolicy(wander_p_change={self.wander.p_change}, approach={self.approach})"
        return f"CenterOfGravityPolicy(wander_p_change={self.wander.p_change})"

    def reset(self) -> None:
        self.wander.reset()

    def act(self, situations: torch.Tensor, sim: Optional[CMOMMT] = None) -> torch.Tensor:
        """Args: situations (E, R, D) (unused), sim. Returns: actions (E, R, 2).

        On CPU the compiled kernel decides (``policies/csrc/baselines.c``), with the actions of
        :meth:`act_torch` bit for bit; elsewhere, or without the kernels, :meth:`act_torch`.
        """
        sim = self._require_sim(sim)
        check_device(situations, "situations")
        lib = baseline_kernels.usable(situations, sim)
        if lib is not None:
            return baseline_kernels.center_of_gravity(
                lib, situations, sim, self.wander, full_speed=self.approach == "full_speed"
            )
        wander = self.wander.act(situations, sim)
        return self._decide_torch(sim, wander)

    def act_torch(self, situations: torch.Tensor, sim: Optional[CMOMMT] = None) -> torch.Tensor:
        """:meth:`act` in torch ops on any device: the reference of the compiled path."""
        sim = self._require_sim(sim)
        return self._decide_torch(sim, self.wander.act(situations, sim))

    def _decide_torch(self, sim: CMOMMT, wander: torch.Tensor) -> torch.Tensor:
        offsets, _, sensed = sim.target_offsets()
        n_sensed = sensed.sum(-1)
        centroid = (offsets * sensed[..., None]).sum(-2) / n_sensed.clamp_min(1)[..., None]
        distance = torch.linalg.vector_norm(centroid, dim=-1)
        if self.approach == "full_speed":
            forward = torch.ones_like(distance)
        else:
            forward = distance / sim.robot_max_speed.clamp_min(1e-12)
        action = heading_action(centroid, sim.robot_heading, forward)
        return torch.where((n_sensed > 0)[..., None], action, wander)
