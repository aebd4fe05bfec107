"""Counter-based random numbers computed with tensor ops.

A shared ``torch.Generator`` cannot make a batched simulator batch-independent: its draws
shift when the number of environments changes. Here every random number is a hash of
``(seed, stream, episode, step, environment, agent, draw)``, so environment ``e`` sees the
same numbers whether it runs alone or among thousands, on any device, with no Python loop.

The hash is Chris Wellons' ``lowbias32`` applied per counter (a sponge: ``h = mix(h ^ c)``),
on int64 tensors holding 32-bit values. Products are formed from 16-bit halves so no
intermediate exceeds 2**63 (signed overflow is never relied upon).
"""

from __future__ import annotations

from typing import Union

import torch

Counter = Union[int, torch.Tensor]

_MASK32 = 0xFFFFFFFF
_M1 = 0x7FEB352D
_M2 = 0x846CA68B
_GOLDEN = 0x9E3779B9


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


def counter_hash(seed: int, *counters: Counter, device: torch.device | str = "cpu") -> torch.Tensor:
    """32-bit hash of ``seed`` and the counters, broadcast over tensor counters.

    Args:
        seed: any Python int (reduced modulo 2**32).
        *counters: ints or int64 tensors (broadcastable); each is reduced modulo 2**32.
        device: device of the result when no counter is a tensor.

    Returns:
        int64 tensor of values in [0, 2**32), of the broadcast shape of the counters.
    """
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
    return (counter_hash(seed, *counters, device=device) >> 8).to(torch.float32) * (1.0 / (1 << 24))
