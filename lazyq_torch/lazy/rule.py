"""The lazy-Q decision rule written once, as its stages (docs/design.md §4.1, §4.3; paper sections 2, 5):
the choices (:class:`LazyRule`), a backend's two searches (:class:`Sets`) and the rule over them (:func:`decide`)."""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple, Optional, Protocol, Union

import torch
from torch import Tensor

from lazyq_torch.aggregators import Aggregator, masked_mean

CANDIDATES = ("memory", "grid")
"""Candidate sources: the K nearest memory entries' actions, or a fixed action grid."""
ORDERS = ("nearest", "mean")
"""Comparator orders among equal bounds."""
SET_SIZE_RULES = ("fixed", "coherence")
"""How k is chosen: as given, or from the memory's coherence (:func:`~lazyq_torch.lazy.values.coherent_set_size`)."""


def _integer(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


@dataclasses.dataclass(frozen=True)
class LazyRule:
    """The stage choices of one lazy-Q decision rule (the defaults are the paper's).

    Args:
        n_candidates: K >= 1 (ignored with ``candidates="grid"``: K is the grid's size).
        set_size: k >= 1 (``set_size_rule="coherence"``: the policy replaces it by the memory's
            most coherent k among ``coherence_set_sizes``).
        action_weight: w >= 0 of the key space ``[s, w a]``.
        aggregator: an :class:`~lazyq_torch.aggregators.Aggregator` or a built-in name (``"min"``:
            the Pessimistic Algorithm, ``"mean"``, ``"max"``).
        candidates: ``"memory"`` or ``"grid"``.
        grid_rotations, grid_forwards: the action grid of ``candidates="grid"``
            (:func:`~lazyq_torch.lazy.candidates.action_grid`).
        order: ``"nearest"`` or ``"mean"``, the comparator's order among equal bounds.
        set_size_rule: ``"fixed"`` or ``"coherence"``; coherence_set_sizes: the k it chooses among.
    """

    n_candidates: int = 10
    set_size: int = 5
    action_weight: float = 1.0
    aggregator: Union[Aggregator, str] = "min"
    candidates: str = "memory"
    grid_rotations: int = 9
    grid_forwards: int = 3
    order: str = "nearest"
    set_size_rule: str = "fixed"
    coherence_set_sizes: tuple[int, ...] = tuple(range(2, 11))

    def __post_init__(self) -> None:
        for name in ("n_candidates", "set_size", "grid_rotations", "grid_forwards"):
            object.__setattr__(self, name, _integer(name, getattr(self, name), 1))
        if isinstance(self.action_weight, bool) or not (float(self.action_weight) >= 0):
            raise ValueError(f"action_weight must be a number >= 0, got {self.action_weight!r}")
        object.__setattr__(self, "action_weight", float(self.action_weight))
        if not isinstance(self.aggregator, Aggregator):
            object.__setattr__(self, "aggregator", Aggregator(self.aggregator))
        if self.aggregator.needs_distances:
            raise ValueError(
                f"aggregator {self.aggregator.name!r} weighs by distance, which the lazy rule does not "
                f"give its similar sets (they are compared by value): use min, mean, max or a "
                f"callable of (values, valid)"
            )
        for name, allowed in (("candidates", CANDIDATES), ("order", ORDERS), ("set_size_rule", SET_SIZE_RULES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        sizes = tuple(_integer("coherence_set_sizes", k, 1) for k in self.coherence_set_sizes)
        if not sizes:
            raise ValueError("coherence_set_sizes must hold at least one set size >= 1, got none")
        object.__setattr__(self, "coherence_set_sizes", sizes)

    @functools.cached_property
    def grid(self) -> Optional[Tensor]:
        """(G, 2) the normalised actions of ``candidates="grid"`` (CPU float32), else None."""
        if self.candidates != "grid":
            return None
        from lazyq_torch.lazy.candidates import action_grid

        return action_grid(self.grid_rotations, self.grid_forwards)

    @property
    def width(self) -> int:
        """K, the number of candidates of a robot."""
        return self.grid_rotations * self.grid_forwards if self.candidates == "grid" else self.n_candidates


class Sets(NamedTuple):
    """The two searches of a decision for B robots.

    Attributes:
        candidates: (B, K) int64 memory entries proposing each candidate (grid candidates: the
            grid row; ``-1``: padding).
        actions: (B, K, 2) the candidates' normalised actions.
        valid: (B, K) bool, False for padding.
        similar: (B, K, k) int64 similar sets (memory entries, ``-1`` for padding).
    """

    candidates: Tensor
    actions: Tensor
    valid: Tensor
    similar: Tensor


class Stages(Protocol):
    """What a backend supplies: the searches of a batch of (transformed) situations."""

    def sets(self, situations: Tensor) -> Sets:
        """Candidates and their similar sets."""


def bounds_of(values: Tensor, sets: Sets, aggregator: Aggregator) -> Tensor:
    """Each candidate's similar-set values reduced by the aggregator, (B, K); ``-inf`` for padded
    candidates and for sets without a valid entry."""
    similar = sets.similar
    bounds = aggregator(values[similar.clamp_min(0)], similar >= 0)
    return torch.where(sets.valid, bounds, torch.full_like(bounds, float("-inf")))


def compare(bounds: Tensor, sets: Sets, values: Tensor, order: str) -> Tensor:
    """The comparator: the index (B,) of the first candidate (nearest first) of the greatest bound;
    ``order="mean"``: among those, the first of the greatest similar-set mean."""
    if order == "mean":
        similar = sets.similar
        means = masked_mean(values[similar.clamp_min(0)], similar >= 0)
        best_bound = bounds.amax(dim=1, keepdim=True)
        bounds = torch.where(bounds == best_bound, means, torch.full_like(means, float("-inf")))
    return bounds.argmax(dim=1)


def decide(stages: Stages, rule: LazyRule, values: Tensor, situations: Tensor) -> tuple[Tensor, Tensor]:
    """The rule for a flat batch of (transformed) situations (B, D): actions (B, 2) and the
    candidates' bounds (B, K) (``-inf`` for padding)."""
    sets = stages.sets(situations)
    bounds = bounds_of(values, sets, rule.aggregator)
    best = compare(bounds, sets, values, rule.order)
    return sets.actions[torch.arange(best.shape[0], device=best.device), best], bounds


__all__ = ["CANDIDATES", "ORDERS", "SET_SIZE_RULES", "LazyRule", "Sets", "Stages", "bounds_of", "compare", "decide"]
