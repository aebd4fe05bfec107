"""Input checks shared by every package (imports nothing from the rest of lazyq_torch)."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def all_finite(tensor: Tensor) -> bool:
    """Whether every value of a tensor is finite (no NaN, no +-inf); True for integer tensors.

    One reduction (``aminmax`` propagates NaN, and an infinity is an extreme):
    ``torch.isfinite(t).all()`` builds boolean tensors in several passes, ~10x slower on CPU.
    """
    if not tensor.is_floating_point() or tensor.numel() == 0:
        return True
    low, high = torch.aminmax(tensor)
    return math.isfinite(float(low)) and math.isfinite(float(high))


__all__ = ["all_finite"]
