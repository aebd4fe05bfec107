"""Candidate sources other than the memory: a fixed grid of actions, in a random order per robot."""

from __future__ import annotations

from typing import Union

import torch
from torch import Tensor

from lazyq_torch.matchers.ties import TieSeeds, draw_tie_seeds, order_rows


def action_grid(n_rotations: int, n_forwards: int, device: Union[str, torch.device] = "cpu") -> Tensor:
    """A fixed grid of normalised actions, (n_rotations * n_forwards, 2) float32, rotation-major.

    Args:
        n_rotations: rotations evenly spaced in [-1, 1] (1 gives rotation 0).
        n_forwards: forward fractions evenly spaced in [0, 1] (1 gives forward 1).

    >>> action_grid(3, 2).tolist()
    [[-1.0, 0.0], [-1.0, 1.0], [0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]]
    """
    if n_rotations < 1 or n_forwards < 1:
        raise ValueError(f"the action grid needs >= 1 rotation and forward, got {n_rotations} x {n_forwards}")
    rotations = torch.linspace(-1.0, 1.0, n_rotations) if n_rotations > 1 else torch.zeros(1)
    forwards = torch.linspace(0.0, 1.0, n_forwards) if n_forwards > 1 else torch.ones(1)
    grid = torch.stack(torch.meshgrid(rotations, forwards, indexing="ij"), dim=-1).reshape(-1, 2)
    return grid.to(device=device, dtype=torch.float32)


def grid_order(n_rows: int, n_grid: int, tie_break: str, seeds: TieSeeds | None, device: torch.device) -> Tensor:
    """(n_rows, G) the grid rows in each robot's order: all at distance 0, ordered by ``tie_break``
    with ``seeds`` as a search's ties are (``"index"``: the grid order)."""
    indices = torch.arange(n_grid, device=device).expand(n_rows, n_grid)
    if tie_break == "index":
        return indices.contiguous()
    distances = torch.zeros((n_rows, n_grid), device=device)
    _, ordered = order_rows(distances, indices.contiguous(), tie_break, seeds, torch.arange(n_rows, device=device))
    return ordered


def grid_candidates(grid: Tensor, n_rows: int, matcher, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """Grid candidates: ids (B, G) (grid rows), actions (B, G, 2), validity (B, G), in the order of
    ``matcher``'s tie rule (one seed draw from its generator, as a search draws)."""
    seeds = draw_tie_seeds(matcher.generator) if matcher.tie_break == "random" else None
    order = grid_order(n_rows, grid.shape[0], matcher.tie_break, seeds, device)
    return order, grid[order], torch.ones(order.shape, dtype=torch.bool, device=device)


__all__ = ["action_grid", "grid_candidates", "grid_order"]
