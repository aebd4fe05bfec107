"""Batched CMOMMT simulator (docs/design.md §2)."""

from lazyq_torch.sim.cmommt import CMOMMT, STREAM_POLICY_BASE, StepResult, wrap_angle
from lazyq_torch.sim.metrics import observed_fraction, performance
from lazyq_torch.sim.rng import counter_hash, counter_uniform

__all__ = [
    "CMOMMT",
    "StepResult",
    "STREAM_POLICY_BASE",
    "wrap_angle",
    "observed_fraction",
    "performance",
    "counter_hash",
    "counter_uniform",
]
