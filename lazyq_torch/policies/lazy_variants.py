"""Beyond the paper: the lazy-Q variants of docs/beyond.md, by their former names.

Every variant is a choice of stages of the one rule (:mod:`lazyq_torch.lazy.rule`), made by
the options of :class:`~lazyq_torch.policies.lazy_q.LazyQPolicy` (``conf/policy/lazy_*.yaml``);
with its defaults the policy is the paper's rule. :data:`VariantLazyQPolicy` is that class,
under the name earlier configs and scripts use.
"""

from __future__ import annotations

from lazyq_torch.lazy.candidates import action_grid
from lazyq_torch.lazy.rule import CANDIDATES, ORDERS
from lazyq_torch.lazy.transforms import smooth_rings
from lazyq_torch.lazy.values import BASELINES, SET_SIZE_RULES, UTILITIES, coherent_set_size
from lazyq_torch.policies.lazy_q import LazyQPolicy

VariantLazyQPolicy = LazyQPolicy
"""The lazy-Q policy with the variants' options (the same class: one rule, many stage choices)."""

SECONDARIES = ORDERS

__all__ = [
    "VariantLazyQPolicy",
    "action_grid",
    "coherent_set_size",
    "smooth_rings",
    "UTILITIES",
    "BASELINES",
    "SET_SIZE_RULES",
    "CANDIDATES",
    "SECONDARIES",
]
