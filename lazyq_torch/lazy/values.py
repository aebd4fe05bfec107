"""Per-entry values: what a similar set's entries are worth to the aggregator (docs/design.md §4.5).

:class:`ValueSpec` chooses them (the sign utility, the team count, a Dyna-style Q, an advantage);
:func:`coherent_set_size` chooses the set size from the memory's coherence.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import torch
from torch import Tensor

from lazyq_torch.coherence import coherence, incoherent_analytic
from lazyq_torch.lazy.rule import SET_SIZE_RULES, LazyRule, Sets, _integer, bounds_of
from lazyq_torch.memory import LazyMemory

UTILITIES = ("sign", "count")
BASELINES = ("none", "situation")


@dataclasses.dataclass(frozen=True)
class ValueSpec:
    """How the per-entry values are computed (docs/design.md §4.5; the defaults are the paper's sign utility).

    Args:
        utility: one of :data:`UTILITIES`.
        discount: in [0, 1); > 0 needs ``n_sweeps`` >= 1.
        n_sweeps: >= 0 sweeps of the Dyna-style Q.
        baseline: one of :data:`BASELINES`; baseline_size: >= 1 entries of the situation baseline.
    """

    utility: str = "sign"
    discount: float = 0.0
    n_sweeps: int = 0
    baseline: str = "none"
    baseline_size: int = 10

    def __post_init__(self) -> None:
        if self.utility not in UTILITIES:
            raise ValueError(f"utility must be one of {UTILITIES}, got {self.utility!r}")
        if self.baseline not in BASELINES:
            raise ValueError(f"baseline must be one of {BASELINES}, got {self.baseline!r}")
        _integer("baseline_size", self.baseline_size, 1)
        _integer("n_sweeps", self.n_sweeps, 0)
        if not (0.0 <= float(self.discount) < 1.0):
            raise ValueError(f"discount must be in [0, 1), got {self.discount}")
        if float(self.discount) > 0 and int(self.n_sweeps) == 0:
            raise ValueError("discount > 0 needs n_sweeps >= 1 (the value is computed by sweeps)")

    def check_memory(self, memory: LazyMemory) -> None:
        if self.utility == "count" and memory.counts is None:
            raise ValueError("utility='count' needs a memory with counts")


def base_utility(memory: LazyMemory, utility: str) -> Tensor:
    """u (N,) float32: the team reward's sign (paper) or the team count after the step."""
    return (memory.counts if utility == "count" else memory.utilities).to(torch.float32)


def value_iteration(utilities: Tensor, next_sets: Sets, rule: LazyRule, discount: float, n_sweeps: int) -> Tensor:
    """Q (N,) float32 after ``n_sweeps`` sweeps of ``Q(j) = u_j + discount * V(s'_j)`` (docs/design.md §4.5).

    Args:
        utilities: (N,) float32 u.
        next_sets: the decision's searches at the N next situations (searched once).
    """
    values = utilities
    for _ in range(int(n_sweeps)):
        best = bounds_of(values, next_sets, rule.aggregator).amax(dim=1)
        values = utilities + float(discount) * torch.where(torch.isfinite(best), best, torch.zeros_like(best))
    return values


def situation_baseline(values: Tensor, neighbours: Tensor) -> Tensor:
    """V(s_j) (N,): the mean value of the entries ``neighbours`` (N, b) (``-1``: padding) nearest to s_j."""
    valid = neighbours >= 0
    gathered = values[neighbours.clamp_min(0)].masked_fill(~valid, 0.0)
    return gathered.sum(1) / valid.sum(1).clamp_min(1)


def entry_values(
    memory: LazyMemory,
    spec: ValueSpec,
    rule: LazyRule,
    sets: Callable[[Tensor], Sets],
    situation_search: Callable[[Tensor, int], Tensor],
) -> Tensor:
    """The values (N,) float32 of the memory's entries under ``spec``.

    Args:
        memory: the (transformed) memory on the decision's device.
        sets: the backend's searches (candidates and similar sets) of a batch of situations.
        situation_search: the backend's ``(situations (n, D), width) -> indices (n, width)``.
    """
    values = base_utility(memory, spec.utility).to(memory.device)
    if spec.n_sweeps > 0:
        values = value_iteration(values, sets(memory.next_situations), rule, spec.discount, spec.n_sweeps)
    if spec.baseline == "situation":
        width = min(int(spec.baseline_size), len(values))
        values = values - situation_baseline(values, situation_search(memory.situations, width))
    return values


def coherent_set_size(
    memory: LazyMemory, set_sizes: Sequence[int] = range(2, 11), action_weight: float = 1.0, seed: int = 0
) -> int:
    """The k of ``set_sizes`` (those <= N) whose negative sets are most coherent (docs/design.md §4.5, §5).

    Args:
        action_weight: w of the key space.
        seed: tie-breaking seed of the coherence matcher.

    Returns:
        k, an int from ``set_sizes`` (the smaller on ties; 1 when none fits the memory).
    """
    sizes = sorted({int(k) for k in set_sizes if 1 <= int(k) <= len(memory)}) or [1]
    real = coherence(memory, set_sizes=sizes, seed=seed, action_weight=action_weight)
    fractions = memory.utility_fractions()
    chance = incoherent_analytic(fractions["positive"], fractions["null"], fractions["negative"], sizes)
    deficits = [1.0 - r / c if c > 0 else 0.0 for r, c in zip(real["negative"], chance["negative"])]
    return sizes[max(range(len(sizes)), key=lambda i: (deficits[i], -sizes[i]))]


__all__ = [
    "BASELINES",
    "SET_SIZE_RULES",
    "UTILITIES",
    "ValueSpec",
    "base_utility",
    "coherent_set_size",
    "entry_values",
    "situation_baseline",
    "value_iteration",
]
