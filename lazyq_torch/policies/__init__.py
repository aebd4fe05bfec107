"""Policies sharing ``act(situations (..., D), sim=None) -> actions (..., 2)``."""

from lazyq_torch.policies.acmommt import ACMOMMTPolicy
from lazyq_torch.policies.base import Policy
from lazyq_torch.policies.center_of_gravity import CenterOfGravityPolicy
from lazyq_torch.policies.lazy_q import LazyQPolicy
from lazyq_torch.policies.random import RandomPolicy

__all__ = ["Policy", "RandomPolicy", "CenterOfGravityPolicy", "ACMOMMTPolicy", "LazyQPolicy"]
