"""Input checks shared by every package (imports nothing from the rest of lazyq_torch)."""

from __future__ import annotations

import math
import os
from typing import Optional

import torch
from torch import Tensor


def all_finite(tensor: Tensor) -> bool:
    """Whether every value of a tensor is finite (no NaN, no +-inf); True for integer tensors.

    One reduction (``aminmax`` propagates NaN, and an infinity is an extreme):
    ``torch.isfinite(t).all()`` builds boolean tensors in several passes, several times slower on CPU.
    """
    if not tensor.is_floating_point() or tensor.numel() == 0:
        return True
    low, high = torch.aminmax(tensor)
    return math.isfinite(float(low)) and math.isfinite(float(high))


def check_device(tensor: Tensor, name: str) -> None:
    """Raise ``ValueError`` naming the device when ``tensor`` is on a device this torch cannot use.

    A CUDA tensor reaching a build of torch without CUDA (or a machine without a GPU) would
    otherwise fail inside torch with ``AssertionError: Torch not compiled with CUDA enabled``.
    Only reads ``tensor.device``: costs nothing on the per-step path.
    """
    device = tensor.device
    if device.type == "cuda" and not torch.cuda.is_available():
        build = (
            "this build of torch has no CUDA support" if torch.version.cuda is None else "no CUDA device is available"
        )
        raise ValueError(f"{name} is on device {device}, but {build}: pass tensors on the CPU (e.g. {name}.cpu())")


def available_memory_bytes() -> Optional[int]:
    """Memory this process can still allocate: MemAvailable (Linux), else the physical memory; None if unknown."""
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_fits(n_bytes: float, what: str) -> None:
    """Raise ``ValueError`` when ``what`` would need more than the available memory (``n_bytes`` estimated)."""
    available = available_memory_bytes()
    if available is not None and n_bytes > available:
        raise ValueError(
            f"{what} would need about {n_bytes:.3g} bytes, more than the {available:.3g} bytes of memory available"
        )


__all__ = ["all_finite", "available_memory_bytes", "check_device", "check_fits"]
