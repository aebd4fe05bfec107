"""Input checks of the :class:`~lazyq_torch.matchers.Matcher` entry points (docs/design.md §7.1)."""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lazyq_torch.checks import all_finite, check_device

ArrayLike = Any
"""A torch tensor, a numpy array, or anything ``torch.as_tensor`` takes."""


def as_matrix(data: ArrayLike, name: str, rows: str, dim: int | None, finite: bool = True) -> Tensor:
    """``data`` (N, D) as a detached float32 tensor on its device (CPU for numpy), or ``ValueError``.

    Args:
        name, rows: what ``data`` is and the letter of its first axis, for messages (``"keys"``, ``"N"``).
        dim: the required D, or None to accept any D >= 1.
        finite: also refuse a NaN or an infinity (:func:`not_finite` is the message).
    """
    if isinstance(data, np.ndarray):
        with np.errstate(over="ignore"):  # overflow to inf is reported below as a ValueError
            array = np.asarray(data, dtype=np.float32)
        # torch.from_numpy warns on read-only arrays (e.g. np.broadcast_to, memory maps).
        tensor = torch.from_numpy(array if array.flags.writeable else array.copy())
    elif isinstance(data, Tensor):
        check_device(data, name)
        tensor = data.detach() if data.requires_grad else data
    else:
        tensor = torch.as_tensor(data)
    expected = f"({rows}, {dim if dim is not None else 'D'})"
    if tensor.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array of shape {expected}, got shape {tuple(tensor.shape)}")
    if dim is not None and tensor.shape[1] != dim:
        raise ValueError(
            f"{name} must have shape {expected} (D = {dim} was fixed by the first add), got shape {tuple(tensor.shape)}"
        )
    if tensor.shape[1] < 1:
        raise ValueError(f"{name} must have shape {expected} with D >= 1, got shape {tuple(tensor.shape)}")
    if tensor.dtype != torch.float32:  # before the finiteness check: float64 values may overflow float32
        tensor = tensor.to(torch.float32)
    if finite and not all_finite(tensor):
        raise ValueError(not_finite(name, tensor))
    return tensor


def not_finite(name: str, tensor: Tensor) -> str:
    """The message of a matrix with a NaN or an infinity."""
    return f"{name} of shape {tuple(tensor.shape)} contain NaN or infinite values"


def check_k(k: int) -> int:
    """Return ``k`` as an int or raise ``ValueError`` unless it is an integer >= 1."""
    if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}")
    return int(k)


def check_device_argument(device: Any, name: str = "device") -> torch.device | None:
    """``device`` as a ``torch.device`` (None stays None), or a ``ValueError`` naming ``name`` when it
    is not a device this torch can use here (CUDA without CUDA, a CUDA index past the devices, MPS)."""
    if device is None:
        return None
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"{name} must be a torch device such as 'cpu', 'cuda' or 'cuda:0', got {device!r}") from None
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            build = "this torch has no CUDA" if torch.version.cuda is None else "no CUDA device is available"
            raise ValueError(f"{name} must be 'cpu' on this machine, got {str(device)!r} ({build})")
        if parsed.index is not None and parsed.index >= torch.cuda.device_count():
            raise ValueError(
                f"{name} must be 'cpu' or 'cuda:0'..'cuda:{torch.cuda.device_count() - 1}' on this "
                f"machine, got {str(device)!r}"
            )
    elif parsed.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise ValueError(f"{name} must be 'cpu' on this machine, got {str(device)!r} (MPS is not available)")
    return parsed


def check_ids(ids: ArrayLike, ntotal: int) -> Tensor:
    """``ids`` (an int, a sequence, an array or a tensor) as (n,) int64 CPU distinct ids in [0, ntotal), in
    order, or ``ValueError``."""
    if isinstance(ids, (bool, np.bool_)):
        raise ValueError(f"ids must be integers in [0, ntotal={ntotal}), got {ids!r}")
    try:  # numpy for the checks: cheaper than torch's small ops
        array = ids.detach().cpu().numpy() if isinstance(ids, Tensor) else np.asarray(ids)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"ids must be a 1-D array of integers, got {type(ids).__name__}") from None
    array = np.atleast_1d(array)
    if array.ndim != 1:
        raise ValueError(f"ids must be a 1-D array of integers, got shape {array.shape}")
    if array.size == 0:
        return torch.empty(0, dtype=torch.int64)
    if array.dtype.kind not in "iu":
        raise ValueError(f"ids must be integers in [0, ntotal={ntotal}), got dtype {array.dtype}")
    low, high = int(array.min()), int(array.max())
    if low < 0 or high >= ntotal:
        raise ValueError(f"ids must be in [0, ntotal={ntotal}), got {low if low < 0 else high}")
    ordered = np.sort(array)
    if array.size > 1 and not (ordered[1:] != ordered[:-1]).all():
        raise ValueError(f"ids must be distinct, got {array.size} ids of which {np.unique(array).size} are distinct")
    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.int64))
