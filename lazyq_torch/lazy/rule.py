"""The lazy-Q decision rule, written once as its stages (DESIGN.md section 4; paper sections 2, 5).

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
from typing import NamedTuple, Optional, Protocol

import torch
from torch import Tensor

from lazyq_torch.aggregators import Aggregator, masked_mean

CANDIDATES = ("memory", "grid")
"""Candidate sources: the K nearest memory entries' actions, or a fixed action grid."""

ORDERS = ("nearest", "mean")
"""Comparator orders among equal bounds."""


@dataclasses.dataclass(frozen=True)
class LazyRule:
    """The stage choices of one lazy-Q decision rule (the defaults are the paper's).

    Args:
        n_candidates: K >= 1 (ignored with ``candidates="grid"``: K is the grid's size).
        set_size: k >= 1.
        action_weight: w >= 0 of the key space ``[s, w a]``.
        aggregator: the reduction over a similar set's values.
        candidates: ``"memory"`` or ``"grid"``.
        grid: (G, 2) normalised actions for ``candidates="grid"``, else None.
        order: ``"nearest"`` or ``"mean"``.
        ring_smoothing: sigma in sectors of the ring blur (0: none); ``n_sectors`` its ring size.
    """

    n_candidates: int = 10
    set_size: int = 5
    action_weight: float = 1.0
    aggregator: Aggregator = dataclasses.field(default_factory=lambda: Aggregator("min"))
    candidates: str = "memory"
    grid: Optional[Tensor] = None
    order: str = "nearest"
    ring_smoothing: float = 0.0
    n_sectors: Optional[int] = None

    def __post_init__(self) -> None:
        for name in ("n_candidates", "set_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if not (self.action_weight >= 0):
            raise ValueError(f"action_weight must be >= 0, got {self.action_weight}")
        if self.candidates not in CANDIDATES:
            raise ValueError(f"candidates must be one of {CANDIDATES}, got {self.candidates!r}")
        if self.candidates == "grid" and (self.grid is None or self.grid.ndim != 2 or self.grid.shape[1] != 2
                                          or self.grid.shape[0] < 1):
            raise ValueError("candidates='grid' needs a (G, 2) action grid")
        if self.order not in ORDERS:
            raise ValueError(f"secondary must be one of {ORDERS}, got {self.order!r}")
        if not (float(self.ring_smoothing) >= 0.0):
            raise ValueError(f"ring_smoothing must be >= 0 (sectors), got {self.ring_smoothing}")

    @property
    def width(self) -> int:
        """K, the number of candidates of a robot."""
        return int(self.grid.shape[0]) if self.candidates == "grid" else int(self.n_candidates)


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


__all__ = ["CANDIDATES", "ORDERS", "LazyRule", "Sets", "Stages", "bounds_of", "compare", "decide"]
