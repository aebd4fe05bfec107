"""Counter-based random numbers computed with tensor ops.

Every random number is a hash of its counters, e.g. ``(seed, stream, episode, step, environment,
agent, draw)`` in the simulator (:mod:`lazyq_torch.sim.rng`) or ``(seed, row, entry)`` in the
matchers' random tie-breaking (:mod:`lazyq_torch.matchers.ties`), so a draw never depends on how
many others are made alongside it, on any device, with no Python loop.

The hash is Chris Wellons' ``lowbias32`` applied per counter (a sponge: ``h = mix(h ^ c)``),
on int64 tensors holding 32-bit values. Products are formed from 16-bit halves so no
intermediate exceeds 2**63 (signed overflow is never relied upon).

On CPU the same integer arithmetic runs in one pass of the compiled kernel ``lq_counter_hash``
(``lazyq_torch/csrc/hash.c``, built by :mod:`lazyq_torch.native`; unsigned 32-bit, exact, so the
results are identical bit for bit) instead of ~50 tensor ops per call; elsewhere, or without a C
compiler, in torch.

This module imports nothing from the rest of the package but :mod:`lazyq_torch.native`.
"""

from __future__ import annotations

import ctypes
from typing import Optional, Union

import torch

from lazyq_torch import native

Counter = Union[int, torch.Tensor]

_MASK32 = 0xFFFFFFFF
_M1 = 0x7FEB352D
_M2 = 0x846CA68B
_GOLDEN = 0x9E3779B9


_SIGNATURES = {
    "lq_counter_hash": "u i p p p p p i p",
}
"""The function of ``hash.c`` and its argument codes (:func:`lazyq_torch.native.declare`)."""


_LIBRARY = native.Library(
    "lazyq_hash",
    [native.CSRC / "hash.c"],
    signatures=_SIGNATURES,
    fallback="the compiled counter hash is unavailable, using torch",
)


library = _LIBRARY.get
"""The compiled hash, built on first use; None when disabled or unbuildable."""


def _mul32(x: torch.Tensor, const: int) -> torch.Tensor:
    """Low 32 bits of ``x * const`` for ``x`` in [0, 2**32), without int64 overflow."""
    low = x * (const & 0xFFFF)
    high = ((x * (const >> 16)) & 0xFFFF) << 16
    return (low + high) & _MASK32


def mix32(x: torch.Tensor) -> torch.Tensor:
    """``lowbias32`` finaliser: a bijection of [0, 2**32) with good avalanche."""
    x = x ^ (x >> 16)
    x = _mul32(x, _M1)
    x = x ^ (x >> 15)
    x = _mul32(x, _M2)
    return x ^ (x >> 16)


def _mix32_int(x: int) -> int:
    """:func:`mix32` on a Python int (the scalar prefix of the counters costs no tensor op)."""
    x ^= x >> 16
    x = (x * _M1) & _MASK32
    x ^= x >> 15
    x = (x * _M2) & _MASK32
    return x ^ (x >> 16)


def _broadcast_shape(shapes: list) -> Optional[tuple]:
    """Broadcast shape of ``shapes`` (torch.broadcast_shapes costs more than a small hash)."""
    ndim = max(len(shape) for shape in shapes)
    result = [1] * ndim
    for shape in shapes:
        for axis, size in enumerate(shape, start=ndim - len(shape)):
            if size != 1:
                if result[axis] not in (1, size):
                    return None  # let torch raise its own error
                result[axis] = size
    return tuple(result)


def _native_hash(h: int, counters: tuple, uniform: bool) -> Optional[torch.Tensor]:
    """The sponge from the first tensor counter on, in the compiled kernel; None if it cannot run."""
    shapes = []
    for c in counters:
        if isinstance(c, torch.Tensor):
            if c.device.type != "cpu":
                return None
            shapes.append(c.shape)
    lib = library()
    if lib is None:
        return None
    shape = _broadcast_shape(shapes)
    if shape is None or len(shape) > 4:
        return None
    grid = (1,) * (4 - len(shape)) + shape
    n_rounds = len(counters)
    kinds = (ctypes.c_int64 * n_rounds)()
    scalars = (ctypes.c_int64 * n_rounds)()
    pointers = (ctypes.c_void_p * n_rounds)()
    strides = (ctypes.c_int64 * (4 * n_rounds))()
    keep = []  # the int64 tensors must outlive the call
    for r, c in enumerate(counters):
        if isinstance(c, torch.Tensor):
            if c.dtype != torch.int64:
                c = c.to(torch.int64)
            keep.append(c)
            kinds[r] = 1
            pointers[r] = c.data_ptr()
            # Strides of c broadcast to the grid: 0 along broadcast axes.
            offset = 4 - c.ndim
            for axis, (size, stride) in enumerate(zip(c.shape, c.stride())):
                strides[4 * r + offset + axis] = stride if size != 1 else 0
        else:
            scalars[r] = int(c) & _MASK32
    out = torch.empty(shape, dtype=torch.float32 if uniform else torch.int64)
    if out.numel():
        native.check(
            lib.lq_counter_hash(
                h,
                n_rounds,
                kinds,
                scalars,
                pointers,
                strides,
                (ctypes.c_int64 * 4)(*grid),
                int(uniform),
                out.data_ptr(),
            ),
            "lq_counter_hash",
        )
    return out


def _split_prefix(seed: int, counters: tuple) -> tuple[int, tuple]:
    """Fold the leading scalar counters into the hash state (a Python int)."""
    h = _mix32_int((int(seed) * _GOLDEN + 0x632BE5AB) & _MASK32)
    for position, c in enumerate(counters):
        if isinstance(c, torch.Tensor):
            return h, counters[position:]
        h = _mix32_int(h ^ (int(c) & _MASK32))
    return h, ()


def counter_prefix(seed: int, *counters: int) -> int:
    """The sponge's 32-bit state after ``seed`` and the integer ``counters`` (what the compiled
    kernels continue from with their own tensor counters)."""
    return _split_prefix(seed, counters)[0]


def counter_hash(seed: int, *counters: Counter, device: torch.device | str = "cpu") -> torch.Tensor:
    """32-bit hash of ``seed`` and the counters, broadcast over tensor counters.

    Args:
        seed: any Python int (reduced modulo 2**32).
        *counters: ints or int64 tensors (broadcastable); each is reduced modulo 2**32.
        device: device of the result when no counter is a tensor.

    Returns:
        int64 tensor of values in [0, 2**32), of the broadcast shape of the counters.
    """
    prefix, rest = _split_prefix(seed, counters)
    if rest:
        fast = _native_hash(prefix, rest, uniform=False)
        if fast is not None:
            return fast
    h: Union[int, torch.Tensor] = _mix32_int((int(seed) * _GOLDEN + 0x632BE5AB) & _MASK32)
    for c in counters:
        if isinstance(c, torch.Tensor):
            c = c.to(dtype=torch.int64) & _MASK32
            h = mix32(c ^ h)
        elif isinstance(h, torch.Tensor):
            h = mix32(h ^ (int(c) & _MASK32))
        else:
            h = _mix32_int(h ^ (int(c) & _MASK32))
    if not isinstance(h, torch.Tensor):
        h = torch.tensor(h, dtype=torch.int64, device=device)
    return h


def counter_uniform(seed: int, *counters: Counter, device: torch.device | str = "cpu") -> torch.Tensor:
    """Uniform float32 numbers in [0, 1) from :func:`counter_hash` (24 bits of it, exact in float32)."""
    prefix, rest = _split_prefix(seed, counters)
    if rest:
        fast = _native_hash(prefix, rest, uniform=True)
        if fast is not None:
            return fast
    return (counter_hash(seed, *counters, device=device) >> 8).to(torch.float32) * (1.0 / (1 << 24))


__all__ = ["Counter", "counter_hash", "counter_prefix", "counter_uniform", "library", "mix32"]
