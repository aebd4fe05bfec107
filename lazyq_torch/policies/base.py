"""The policy interface shared by hand-written and lazy-learned policies."""

from __future__ import annotations

import math
from typing import Optional

import torch

from lazyq_torch.sim.cmommt import CMOMMT, wrap_angle


class Policy:
    """A team policy: ``act(situations (..., D), sim=None) -> actions (..., 2)``.

    Actions are normalised as :meth:`lazyq_torch.sim.CMOMMT.step` expects: ``[..., 0]``
    rotation / pi in [-1, 1], ``[..., 1]`` forward / max speed in [0, 1]. Hand-written policies
    read the simulator state they need from ``sim``; learned policies use only ``situations``.
    Policies may hold state across steps (a held random action); it restarts whenever the
    simulator has just been reset (``sim.t == 0``) or the batch shape changes.
    """

    requires_sim: bool = False

    def act(self, situations: torch.Tensor, sim: Optional[CMOMMT] = None) -> torch.Tensor:
        raise NotImplementedError

    def reset(self) -> None:
        """Forget any state held across steps."""

    def _require_sim(self, sim: Optional[CMOMMT]) -> CMOMMT:
        if sim is None:
            raise ValueError(f"{type(self).__name__}.act needs the simulator: call act(situations, sim)")
        return sim


def heading_action(direction: torch.Tensor, heading: torch.Tensor, forward: torch.Tensor) -> torch.Tensor:
    """Normalised action that turns a robot towards a world-frame direction and moves.

    Args:
        direction: (..., 2) world-frame vector to head along (need not be unit).
        heading: (...) current robot heading, radians.
        forward: (...) forward fraction of the max speed, clipped to [0, 1].

    Returns:
        (..., 2) normalised action.
    """
    desired = torch.atan2(direction[..., 1], direction[..., 0])
    rotation = wrap_angle(desired - heading) / math.pi
    return torch.stack((rotation.clamp(-1.0, 1.0), forward.clamp(0.0, 1.0)), dim=-1)
