"""The lazy-Q decision rule, written once as its stages (docs/design.md §4; paper sections 2, 5).

For B robots with situations s (B, D), over a frozen memory of N entries (s_i, a_i) with a
value v_i per entry (the team reward's sign by default)::

    s        = transform(s)                      # identity (paper), a ring blur, a learned embedding
    c, a_c   = candidates(s)                     # K proposals per robot, nearest first
    S        = similar_sets(s, a_c)              # k nearest keys [s_i, w a_i] to [s, w a_c]
    bound    = aggregate(v[S])                   # min = the Pessimistic Algorithm
    best     = compare(bound, S)                 # greatest bound; ties: the nearest candidate
    action   = a_c[best]

:func:`decide` below is exactly this; a backend (:mod:`lazyq_torch.lazy.backends`) supplies the
two searches (``sets``: candidates and similar sets) and may fuse the whole rule into one
compiled call, but it never changes it: a backend that cannot compute a configuration exactly
declines it, and the torch stages run instead. Each stage is a named, replaceable choice of a
:class:`LazyRule`:

* ``candidates``: ``"memory"`` (the paper: the actions of the K entries nearest to s by
  situation, in the situation matcher's tie order) or ``"grid"`` (a fixed grid of actions, the
  same for every robot, in a random order per robot drawn with the situation matcher's tie rule,
  so that equal bounds are broken at random as among equidistant memory candidates);
* the similar sets: always the k nearest keys in ``[s_i, w a_i]``, ties by the key matcher's rule;
* the per-entry values ``v`` (:mod:`lazyq_torch.lazy.values`): utility ``"sign"`` or
  ``"count"``, optionally a Dyna-style Q over the memory's transitions and a situation baseline;
* ``aggregator``: any :class:`~lazyq_torch.aggregators.Aggregator` (``min``, ``mean``, ``max``
  or a callable);
* ``order``: the comparator's order among equal bounds, ``"nearest"`` (the paper: the candidate
  nearest to s, random among equidistant ones) or ``"mean"`` (the largest mean value of the
  similar set first, then the nearest);
* ``transform``: ``ring_smoothing`` sigma > 0 blurs each sensor ring of memory and queries alike
  before any matching (:func:`lazyq_torch.lazy.transforms.smooth_rings`); a learned embedding
  (``situation_transform``, :mod:`lazyq_torch.lazy.learned`) maps both to a float32 tensor of
  its own dimension d before any matching (the keys become ``[phi(s), w a]``).
"""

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
        set_size: k >= 1 (with ``set_size_rule="coherence"`` the policy replaces it by the
            memory's most coherent k among ``coherence_set_sizes``).
        action_weight: w >= 0 of the key space ``[s, w a]``.
        aggregator: the reduction over a similar set's values: an
            :class:`~lazyq_torch.aggregators.Aggregator` or a built-in name (``"min"``: the
            Pessimistic Algorithm, ``"mean"``, ``"max"``).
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
        if self.candidates not in CANDIDATES:
            raise ValueError(f"candidates must be one of {CANDIDATES}, got {self.candidates!r}")
        if self.order not in ORDERS:
            raise ValueError(f"order must be one of {ORDERS}, got {self.order!r}")
        if self.set_size_rule not in SET_SIZE_RULES:
            raise ValueError(f"set_size_rule must be one of {SET_SIZE_RULES}, got {self.set_size_rule!r}")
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
        candidates: (B, K) int64 memory entries proposing each candidate (``-1``: padding; for
            grid candidates the grid row).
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
        """Candidates and their similar sets (stages 2 and 3)."""


def bounds_of(values: Tensor, sets: Sets, aggregator: Aggregator) -> Tensor:
    """Stage 4: each candidate's similar-set values reduced by the aggregator, (B, K);
    ``-inf`` for padded candidates and for sets without a valid entry."""
    similar = sets.similar
    bounds = aggregator(values[similar.clamp_min(0)], similar >= 0)
    return torch.where(sets.valid, bounds, torch.full_like(bounds, float("-inf")))


def compare(bounds: Tensor, sets: Sets, values: Tensor, order: str) -> Tensor:
    """Stage 5, the action comparator: the index (B,) of the candidate with the greatest bound.

    Candidates come nearest first (random among equal distances), and ``argmax`` returns the
    first maximum, so ties go to the nearest candidate (``order="nearest"``); with
    ``order="mean"``, the candidates at the greatest bound compete first on the mean value of
    their similar set.
    """
    if order == "mean":
        similar = sets.similar
        means = masked_mean(values[similar.clamp_min(0)], similar >= 0)
        best_bound = bounds.amax(dim=1, keepdim=True)
        bounds = torch.where(bounds == best_bound, means, torch.full_like(means, float("-inf")))
    return bounds.argmax(dim=1)


def decide(stages: Stages, rule: LazyRule, values: Tensor, situations: Tensor) -> tuple[Tensor, Tensor]:
    """The decision rule for a flat batch of (transformed) situations (B, D).

    Returns:
        actions (B, 2) and the bounds (B, K) of the candidates (``-inf`` for padding).
    """
    sets = stages.sets(situations)
    bounds = bounds_of(values, sets, rule.aggregator)
    best = compare(bounds, sets, values, rule.order)
    return sets.actions[torch.arange(best.shape[0], device=best.device), best], bounds


__all__ = ["CANDIDATES", "ORDERS", "SET_SIZE_RULES", "LazyRule", "Sets", "Stages", "bounds_of", "compare", "decide"]
