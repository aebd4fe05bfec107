"""Aggregators: reduce the utilities of a similar set to one bound (docs/design.md §4, step 3).

``Aggregator("min")`` is the paper's Pessimistic Algorithm (the lower bound of the utilities of
the k most similar situation-action pairs); ``"mean"`` and ``"max"`` are for ablations. The
reduction is over the last axis, batched over any leading shape, with an optional validity mask
for the padding a matcher returns when the memory holds fewer than k entries.

``Aggregator("inverse_distance", delta=1e-3)`` weights each entry by its distance to the query,
NEC's kernel ``w_i = 1 / (d_i + delta)`` (Pritzel et al. 2017): a weighted mean
``sum w_i v_i / sum w_i``. It needs the distances of the search (``forward(values, valid,
distances)``; :attr:`Aggregator.needs_distances` is True), so a consumer that has only the
values (e.g. a lazy decision backend that never computes the distances) must refuse it.

**Fully-invalid rows give** ``-inf`` for every reduction: the bound feeds an argmax over the K
candidates, and a candidate with no evidence at all must never be chosen over one with some
(NaN would poison the argmax, 0 or ``+inf`` would favour the unknown).

Example:
    >>> import torch
    >>> utilities = torch.tensor([[1.0, 0.0, -1.0], [1.0, 1.0, 0.0]])  # (K, k)
    >>> valid = torch.tensor([[True, True, True], [True, True, False]])
    >>> Aggregator("min")(utilities, valid).tolist()
    [-1.0, 1.0]
    >>> Aggregator("mean")(utilities, torch.zeros(2, 3, dtype=torch.bool)).tolist()
    [-inf, -inf]
    >>> distances = torch.tensor([[0.0, 1.0, 1.0], [1.0, 1.0, 1.0]])  # the search's distances
    >>> Aggregator("inverse_distance", delta=1.0)(utilities, valid, distances).tolist()  # weights 1, 1/2, 1/2
    [0.25, 1.0]
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

Reduction = Callable[..., Tensor]
"""``reduction(values (*, k) float, valid (*, k) bool) -> reduced (*)``, or with
``needs_distances`` ``reduction(values, valid, distances (*, k) float) -> reduced (*)``; called
with at least one valid entry per row wherever its result is used (fully-invalid rows are
overwritten)."""


def masked_min(values: Tensor, valid: Tensor) -> Tensor:
    """Minimum over the valid entries of the last axis: the pessimistic lower bound."""
    return values.masked_fill(~valid, float("inf")).amin(dim=-1)


def masked_mean(values: Tensor, valid: Tensor) -> Tensor:
    """Mean over the valid entries of the last axis.

    The sum runs in order along k (``acc = 0; acc = acc + v_j``), not in ``torch.sum``'s
    unspecified order, so it is a fixed function of the set in its similar-set order, and the
    compiled decision kernel, which sums the same way, gives the same bits on any values.
    """
    kept = values.masked_fill(~valid, 0.0)
    total = torch.zeros_like(kept[..., 0])
    for j in range(kept.shape[-1]):
        total = total + kept[..., j]
    return total / valid.sum(dim=-1).clamp(min=1)


def masked_max(values: Tensor, valid: Tensor) -> Tensor:
    """Maximum over the valid entries of the last axis."""
    return values.masked_fill(~valid, float("-inf")).amax(dim=-1)


def inverse_distance_mean(values: Tensor, valid: Tensor, distances: Tensor, delta: float = 1e-3) -> Tensor:
    """NEC's kernel-weighted mean over the valid entries of the last axis: ``sum w_j v_j / sum
    w_j`` with ``w_j = 1 / (d_j + delta)`` (0 for invalid entries), both sums in order along k
    (as :func:`masked_mean`). Equal distances give the plain mean; an entry at distance 0
    weighs ``1 / delta``."""
    weights = torch.where(valid, 1.0 / (distances.to(values.dtype) + delta), torch.zeros_like(values))
    kept = values.masked_fill(~valid, 0.0)
    total = torch.zeros_like(kept[..., 0])
    weight = torch.zeros_like(kept[..., 0])
    for j in range(kept.shape[-1]):
        total = total + weights[..., j] * kept[..., j]
        weight = weight + weights[..., j]
    return total / torch.where(weight > 0, weight, torch.ones_like(weight))


_REDUCTIONS: dict[str, Reduction] = {"min": masked_min, "mean": masked_mean, "max": masked_max}

REDUCTIONS: tuple[str, ...] = tuple(_REDUCTIONS)
"""Names of the reductions of values alone: ``("min", "mean", "max")``."""

WEIGHTED_REDUCTIONS: tuple[str, ...] = ("inverse_distance",)
"""Names of the reductions that weight by the search distances (:attr:`Aggregator.needs_distances`)."""


class Aggregator(nn.Module):
    """Reduce values (*, k) over the last axis to (*), ignoring invalid entries.

    Args:
        reduction: ``"min"`` (the Pessimistic Algorithm), ``"mean"``, ``"max"``,
            ``"inverse_distance"`` (NEC's distance-weighted mean, see the module docstring), or a
            callable ``(values (*, k), valid (*, k) bool) -> (*)`` (as einops' ``reduce`` takes
            either); with ``needs_distances=True`` the callable is ``(values, valid, distances)``.
        delta: the ``delta`` of ``w_i = 1 / (d_i + delta)`` (``"inverse_distance"`` only;
            NEC's 1e-3), a finite number > 0.
        needs_distances: whether a callable ``reduction`` takes the distances (for a named
            reduction it is fixed by the name).

    Shapes:
        values: (*, k), any numeric dtype; integers (e.g. int8 utilities) become the default
        float dtype. valid: (*, k) bool, or None for all valid. distances: (*, k) the search's
        distances (finite, >= 0 where valid), or None; required when :attr:`needs_distances`.
        Output: (*) float, ``-inf`` where a row has no valid entry (see the module docstring).

    Attributes:
        name: the reduction's name.
        needs_distances: ``forward`` must be given the distances: a consumer that cannot give
            them refuses this aggregator when it is built.

    Raises:
        ValueError: unknown reduction name, ``delta`` out of range; in ``forward``, values
            without a k axis, ``valid`` or ``distances`` of another shape, ``valid`` not bool,
            missing or negative / non-finite distances where needed, or a callable returning
            the wrong shape.
    """

    def __init__(
        self, reduction: str | Reduction = "min", *, delta: float = 1e-3, needs_distances: bool | None = None
    ) -> None:
        super().__init__()
        if isinstance(delta, bool) or not isinstance(delta, (int, float)) or not math.isfinite(delta) or delta <= 0:
            raise ValueError(f"delta must be a finite number > 0, got {delta!r}")
        self.delta = float(delta)
        names = REDUCTIONS + WEIGHTED_REDUCTIONS
        if isinstance(reduction, str):
            if reduction not in names:
                raise ValueError(f"reduction must be one of {names} or a callable, got {reduction!r}")
            if needs_distances is not None and bool(needs_distances) != (reduction in WEIGHTED_REDUCTIONS):
                raise ValueError(
                    f"needs_distances must be None or {reduction in WEIGHTED_REDUCTIONS} for the "
                    f"{reduction!r} reduction, got {needs_distances!r}"
                )
            self.name = reduction
            self.needs_distances = reduction in WEIGHTED_REDUCTIONS
            if self.needs_distances:
                self.reduction = functools.partial(inverse_distance_mean, delta=self.delta)
            else:
                self.reduction = _REDUCTIONS[reduction]
        elif callable(reduction):
            self.name = getattr(reduction, "__name__", type(reduction).__name__)
            self.reduction = reduction
            self.needs_distances = bool(needs_distances)
        else:
            raise ValueError(f"reduction must be one of {names} or a callable, got {reduction!r}")

    def forward(self, values: Tensor, valid: Tensor | None = None, distances: Tensor | None = None) -> Tensor:
        """Reduce over the last axis.

        Args:
            values: (*, k) utilities.
            valid: (*, k) bool mask, True where the entry counts; None means all valid.
            distances: (*, k) the entries' distances to the query (a matcher's ``search``
                distances); needed when :attr:`needs_distances`, otherwise checked for shape
                and ignored.

        Returns:
            (*) reduced values, ``-inf`` for rows without a valid entry.
        """
        values = torch.as_tensor(values)
        if values.ndim < 1:
            raise ValueError(f"values must have shape (*, k) with a k axis, got shape {tuple(values.shape)}")
        if not values.is_floating_point():
            values = values.to(torch.get_default_dtype())
        if valid is None:
            valid = torch.ones(values.shape, dtype=torch.bool, device=values.device)
        else:
            valid = torch.as_tensor(valid, device=values.device)
            if valid.shape != values.shape:
                raise ValueError(
                    f"valid must have the shape of values, (*, k) = {tuple(values.shape)}, "
                    f"got shape {tuple(valid.shape)}"
                )
            if valid.dtype != torch.bool:
                raise ValueError(f"valid must be a bool tensor, got dtype {valid.dtype}")
        if distances is None and self.needs_distances:
            raise ValueError(
                f"distances are needed by the {self.name!r} aggregator (it weights each entry by its "
                "distance): pass the search's distances (*, k), forward(values, valid, distances)"
            )
        if distances is not None:
            distances = torch.as_tensor(distances, device=values.device)
            if distances.shape != values.shape:
                raise ValueError(
                    f"distances must have the shape of values, (*, k) = {tuple(values.shape)}, "
                    f"got shape {tuple(distances.shape)}"
                )
            if self.needs_distances:
                if not distances.is_floating_point():
                    distances = distances.to(values.dtype)
                used = distances[valid]
                if not bool(torch.isfinite(used).all()) or bool((used < 0).any()):
                    raise ValueError("distances must be finite and >= 0 wherever valid is True")
        if values.shape[-1] == 0:  # amin/amax refuse empty axes; every row is fully invalid
            return values.new_full(values.shape[:-1], float("-inf"))
        if self.needs_distances:
            reduced = torch.as_tensor(self.reduction(values, valid, distances))
        else:
            reduced = torch.as_tensor(self.reduction(values, valid))
        if not reduced.is_floating_point():  # -inf needs a float dtype
            reduced = reduced.to(values.dtype)
        if reduced.shape != values.shape[:-1]:
            raise ValueError(
                f"reduction {self.name!r} must return shape (*) = {tuple(values.shape[:-1])}, "
                f"got {tuple(reduced.shape)}"
            )
        return reduced.masked_fill(~valid.any(dim=-1), float("-inf"))

    def extra_repr(self) -> str:
        return f"{self.name!r}, delta={self.delta:g}" if self.name in WEIGHTED_REDUCTIONS else repr(self.name)


__all__ = [
    "REDUCTIONS",
    "WEIGHTED_REDUCTIONS",
    "Aggregator",
    "Reduction",
    "inverse_distance_mean",
    "masked_max",
    "masked_mean",
    "masked_min",
]
