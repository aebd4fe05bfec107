"""Aggregators: reduce the utilities of a similar set to one bound (docs/design.md §4, step 3).

``Aggregator("min")`` is the paper's Pessimistic Algorithm (the lower bound of the utilities of
the k most similar situation-action pairs); ``"mean"`` and ``"max"`` are for ablations. The
reduction is over the last axis, batched over any leading shape, with an optional validity mask
for the padding a matcher returns when the memory holds fewer than k entries.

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
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

Reduction = Callable[[Tensor, Tensor], Tensor]
"""``reduction(values (*, k) float, valid (*, k) bool) -> reduced (*)``; called with at least
one valid entry per row wherever its result is used (fully-invalid rows are overwritten)."""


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


_REDUCTIONS: dict[str, Reduction] = {"min": masked_min, "mean": masked_mean, "max": masked_max}

REDUCTIONS: tuple[str, ...] = tuple(_REDUCTIONS)
"""Names :class:`Aggregator` accepts: ``("min", "mean", "max")``."""


class Aggregator(nn.Module):
    """Reduce values (*, k) over the last axis to (*), ignoring invalid entries.

    Args:
        reduction: ``"min"`` (the Pessimistic Algorithm), ``"mean"``, ``"max"``, or a callable
            ``(values (*, k), valid (*, k) bool) -> (*)`` (as einops' ``reduce`` takes either).

    Shapes:
        values: (*, k), any numeric dtype; integers (e.g. int8 utilities) become the default
        float dtype. valid: (*, k) bool, or None for all valid. Output: (*) float, ``-inf``
        where a row has no valid entry (see the module docstring).

    Raises:
        ValueError: a reduction that is neither a known name nor a callable; in ``forward``, values
            without a k axis, ``valid`` of another shape or not bool, or a callable returning the wrong shape.
    """

    def __init__(self, reduction: str | Reduction = "min") -> None:
        super().__init__()
        if isinstance(reduction, str):
            if reduction not in _REDUCTIONS:
                raise ValueError(f"reduction must be one of {REDUCTIONS} or a callable, got {reduction!r}")
            self.name = reduction
            self.reduction = _REDUCTIONS[reduction]
        elif callable(reduction):
            self.name = getattr(reduction, "__name__", type(reduction).__name__)
            self.reduction = reduction
        else:
            raise ValueError(f"reduction must be one of {REDUCTIONS} or a callable, got {reduction!r}")

    def forward(self, values: Tensor, valid: Tensor | None = None) -> Tensor:
        """Reduce over the last axis.

        Args:
            values: (*, k) utilities.
            valid: (*, k) bool mask, True where the entry counts; None means all valid.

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
        if values.shape[-1] == 0:  # amin/amax refuse empty axes; every row is fully invalid
            return values.new_full(values.shape[:-1], float("-inf"))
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
        return repr(self.name)


__all__ = ["REDUCTIONS", "Aggregator", "Reduction", "masked_max", "masked_mean", "masked_min"]
