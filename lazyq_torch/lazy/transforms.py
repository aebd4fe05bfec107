"""Situation transforms applied before any matching, to memory and queries alike (docs/design.md §4.5)."""

from __future__ import annotations

import torch


def ring_weights(sigma: float, n_sectors: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """The (S, S) circulant blur of :func:`smooth_rings`: ``exp(-d(i, j)^2 / (2 sigma^2))``,
    columns normalised to sum 1, ``d(i, j) = min(|i - j|, S - |i - j|)``."""
    if not sigma > 0:
        raise ValueError(f"ring_smoothing must be > 0, got {sigma}")
    i = torch.arange(n_sectors, device=device)
    gap = (i[:, None] - i[None, :]).abs()
    gap = torch.minimum(gap, n_sectors - gap).to(torch.float32)
    weights = torch.exp(-0.5 * (gap / float(sigma)) ** 2)
    return weights / weights.sum(0, keepdim=True)


def smooth_rings(
    situations: torch.Tensor, sigma: float, n_sectors: int, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Circular Gaussian blur of every ring of ``n_sectors`` sectors (each ring times :func:`ring_weights`).

    Args:
        situations: (..., D) float32, D a multiple of ``n_sectors``.
        sigma: the blur's width in sectors (> 0).
        n_sectors: S.
        weights: :func:`ring_weights` ``(sigma, n_sectors)`` on the situations' device, if at hand.

    Returns:
        (..., D) float32: sums per ring kept, zero rings stay zero.

    >>> smooth_rings(torch.tensor([[1.0, 0.0, 0.0, 0.0]]), 1.0, 4).sum().item()
    1.0
    """
    D = situations.shape[-1]
    if n_sectors < 1 or D % n_sectors:
        raise ValueError(f"situation dimension {D} is not a multiple of the ring's {n_sectors} sectors")
    if weights is None:
        weights = ring_weights(sigma, n_sectors, situations.device)
    # one (rings, S) @ (S, S) product: faster than a batched matmul's dispatch (act blurs every step)
    rings = situations.to(torch.float32).reshape(-1, n_sectors)
    return torch.mm(rings, weights).reshape(situations.shape)


#: Readings of a sector's sensor as situation components (docs/design.md §4.5).
SENSOR_ENCODINGS = ("proximity", "distance", "distance_zero")


def encode_situations(situations: torch.Tensor, encoding: str) -> torch.Tensor:
    """Re-encode proximity situations (the simulator's ``1 - d / range``, 0 = nothing sensed).

    Args:
        situations: (..., D) float32 proximities in [0, 1].
        encoding: one of :data:`SENSOR_ENCODINGS`: ``proximity``; ``distance`` ``1 - p`` (the same
            L1 distances and decisions); ``distance_zero`` ``1 - p`` but 0 where nothing is sensed.

    Returns:
        (..., D) float32; ``proximity`` returns ``situations`` itself.

    >>> encode_situations(torch.tensor([0.0, 0.25, 1.0]), "distance_zero").tolist()
    [0.0, 0.75, 0.0]
    """
    if encoding == "proximity":
        return situations
    if encoding == "distance":
        return 1.0 - situations
    if encoding == "distance_zero":
        return torch.where(situations > 0, 1.0 - situations, torch.zeros_like(situations))
    raise ValueError(f"sensor_encoding must be one of {', '.join(SENSOR_ENCODINGS)}, got {encoding!r}")


__all__ = ["SENSOR_ENCODINGS", "encode_situations", "ring_weights", "smooth_rings"]
