"""How robots and targets move in the arena (docs/design.md §2), with torch ops on any device.

Robots rotate, then move forward, and stop at the wall (projected back onto the disk). Targets
keep their own speed, turn to the new heading they were dealt, and are reflected at the wall.
Every function takes and returns (E, ...) tensors; :class:`~lazyq_torch.sim.CMOMMT` draws the
random numbers and keeps the state. The compiled step (:mod:`lazyq_torch.sim.kernels`) computes
the same float32 operations in the same order.
"""

from __future__ import annotations

import math

import torch

TWO_PI = 2.0 * math.pi


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap angles to [-pi, pi)."""
    return torch.remainder(angle + math.pi, TWO_PI) - math.pi


def project_inside(pos: torch.Tensor, arena_radius: torch.Tensor) -> torch.Tensor:
    """Positions (E, ..., 2) projected back onto the disk of radius ``arena_radius`` (E,)."""
    radius = arena_radius.view(-1, *([1] * (pos.ndim - 2)))
    norm = torch.linalg.vector_norm(pos, dim=-1)
    scale = torch.where(norm > radius, radius / norm.clamp_min(1e-12), torch.ones_like(norm))
    return pos * scale[..., None]


def move_robots(
    robot_pos: torch.Tensor,
    robot_heading: torch.Tensor,
    actions: torch.Tensor,
    robot_max_speed: torch.Tensor,
    arena_radius: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The robots' positions (E, R, 2) and headings (E, R) after ``actions`` (E, R, 2).

    ``actions[..., 0]`` is the rotation / pi, clipped to [-1, 1]; ``actions[..., 1]`` the
    forward move / ``robot_max_speed`` (R,), clipped to [0, 1]. Robots rotate, then move; they
    stop at the wall.
    """
    rotation = actions[..., 0].clamp(-1.0, 1.0) * math.pi
    forward = actions[..., 1].clamp(0.0, 1.0) * robot_max_speed
    heading = wrap_angle(robot_heading + rotation)
    direction = torch.stack((heading.cos(), heading.sin()), dim=-1)
    return project_inside(robot_pos + forward[..., None] * direction, arena_radius), heading


def move_targets(
    target_pos: torch.Tensor,
    target_heading: torch.Tensor,
    target_speed: torch.Tensor,
    arena_radius: torch.Tensor,
    turn: torch.Tensor,
    new_heading: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The targets' positions (E, M, 2) and headings (E, M) after one step.

    Where ``turn`` (E, M) bool, a target takes ``new_heading`` (E, M); then every target moves
    ``target_speed`` (E, M) along its heading and is reflected at the wall.
    """
    heading = torch.where(turn, new_heading, target_heading)
    unit = torch.stack((heading.cos(), heading.sin()), dim=-1)
    pos = target_pos + target_speed[..., None] * unit

    # Reflection at the wall: mirror the overshoot back inside along the normal and the
    # heading about the wall normal (a small-step approximation of the exact bounce point,
    # exact for radial motion; speeds are far below the radius).
    radius = arena_radius[:, None]
    norm = torch.linalg.vector_norm(pos, dim=-1)
    outside = norm > radius
    normal = pos / norm.clamp_min(1e-12)[..., None]
    reflected_pos = pos - 2.0 * (norm - radius)[..., None] * normal
    mirrored = unit - 2.0 * (unit * normal).sum(-1, keepdim=True) * normal
    pos = torch.where(outside[..., None], reflected_pos, pos)
    pos = project_inside(pos, arena_radius)
    # atan2 only where a target bounced (few of them); on strided views like the dense
    # version's, so torch takes the same (scalar) atan2 and the headings are bit-identical.
    bounced = outside.reshape(-1).nonzero().squeeze(1)
    if bounced.numel():
        rows = mirrored.reshape(-1, 2).index_select(0, bounced)
        heading = heading.clone()
        heading.view(-1)[bounced] = torch.atan2(rows[:, 1], rows[:, 0])
    return pos, heading
