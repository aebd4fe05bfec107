"""What each robot senses (docs/design.md §2), with torch ops on any device.

A robot senses every target and every other robot within its ``sensor_range``. Its situation is
two rings of S sectors around its heading, the targets ring then the robots ring: a component is
the proximity ``1 - d / range`` of the nearest sensed entity of its sector, 0 where none is. A
target is observed when at least one robot senses it. The compiled sensing
(:mod:`lazyq_torch.sim.kernels`) computes the same float32 operations in the same order.
"""

from __future__ import annotations

import torch

from lazyq_torch.sim.motion import TWO_PI


def target_offsets(
    robot_pos: torch.Tensor, target_pos: torch.Tensor, sensor_range: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World-frame offsets from each robot (E, R, 2) to each target (E, M, 2).

    Returns:
        offsets (E, R, M, 2), distances (E, R, M), sensed (E, R, M) bool (distance <= range).
    """
    offsets = target_pos[:, None, :, :] - robot_pos[:, :, None, :]
    distances = torch.linalg.vector_norm(offsets, dim=-1)
    sensed = distances <= sensor_range[None, :, None]
    return offsets, distances, sensed


def robot_offsets(
    robot_pos: torch.Tensor, sensor_range: torch.Tensor, self_mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World-frame offsets from each robot (dim 1) to each other robot (dim 2).

    Args:
        self_mask: (R, R) bool, True on the diagonal.

    Returns:
        offsets (E, R, R, 2), distances (E, R, R), sensed (E, R, R) bool, False on the
        diagonal (a robot never senses itself).
    """
    offsets = robot_pos[:, None, :, :] - robot_pos[:, :, None, :]
    distances = torch.linalg.vector_norm(offsets, dim=-1)
    sensed = (distances <= sensor_range[None, :, None]) & ~self_mask
    return offsets, distances, sensed


def sense(
    robot_pos: torch.Tensor,
    robot_heading: torch.Tensor,
    target_pos: torch.Tensor,
    sensor_range: torch.Tensor,
    self_mask: torch.Tensor,
    n_sectors: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Situations (E, R, 2S) and observed (E, M).

    Only sensed pairs (a few percent of all robot-entity pairs) get a bearing: the atan2, the
    sector and the scatter run on those alone; bearings are computed from strided (n, 2) views,
    as the dense (E, R, M, 2) offsets would give them, so torch uses the same atan2 and the
    results are those of the dense computation bit for bit (unsensed pairs only ever
    contributed proximity 0 to a max over non-negatives).
    """
    E, R, S = robot_pos.shape[0], robot_pos.shape[1], n_sectors
    t_off, t_dist, t_sensed = target_offsets(robot_pos, target_pos, sensor_range)
    r_off, r_dist, r_sensed = robot_offsets(robot_pos, sensor_range, self_mask)
    situations = torch.zeros(E, R, 2 * S, device=robot_pos.device)
    offsets, distances, owners, columns = [], [], [], []
    for column, (off, dist, sensed) in enumerate(((t_off, t_dist, t_sensed), (r_off, r_dist, r_sensed))):
        if sensed.shape[2] == 0:
            continue
        pairs = sensed.reshape(-1).nonzero().squeeze(1)
        if not pairs.numel():
            continue
        offsets.append(off.reshape(-1, 2).index_select(0, pairs))
        distances.append(dist.reshape(-1).index_select(0, pairs))
        owners.append(pairs // sensed.shape[2])  # e * R + r, the sensing robot
        columns.append(torch.full_like(pairs, column * S))
    if offsets:
        offsets, distances = torch.cat(offsets), torch.cat(distances)
        owners, columns = torch.cat(owners), torch.cat(columns)
        bearing = torch.atan2(offsets[:, 1], offsets[:, 0]) - robot_heading.reshape(-1)[owners]
        bearing = torch.remainder(bearing, TWO_PI)
        sector = (bearing * (n_sectors / TWO_PI)).floor().long().clamp_(0, S - 1)
        proximity = 1.0 - distances / sensor_range[owners % R]
        # Nearest entity of the sector = largest proximity.
        situations.view(-1).scatter_reduce_(
            0, owners * (2 * S) + columns + sector, proximity, reduce="amax", include_self=True
        )
    observed = t_sensed.any(dim=1)
    return situations, observed
