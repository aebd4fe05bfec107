"""A plain CMOMMT step, one environment at a time, as a direct reading of the paper writes it.

The baseline of ``bench_sim.py``: numpy arrays for one environment's state and Python loops
over robots and targets (docs/design.md §2; paper section 3), no batching, no tensors. It
follows :class:`lazyq_torch.sim.CMOMMT` step for step (robots rotate then move and stop at the
wall; targets move, bounce off the wall; then sensing rings, observation and team reward), in
float64, so ``tests/test_reference_sim.py`` checks the two against each other on identical
states and actions (equal up to float32 rounding).

Target turns are the only randomness of a step. :class:`lazyq_torch.sim.CMOMMT` draws them from
its counter-based generator; this reference draws them from numpy's generator (the benchmark
needs them only to cost the same), and the equality test uses ``p_turn = 0``.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np


def wrap_angle(angle: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class ReferenceCMOMMT:
    """One CMOMMT environment: R robots and M targets in a disk.

    Args:
        n_robots: R.
        n_targets: M.
        arena_radius: radius of the disk.
        sensor_range: range of every robot.
        robot_max_speed: distance per step at full forward speed.
        target_max_speed: target speeds are uniform in [0, target_max_speed].
        p_turn: probability per step that a target draws a new heading.
        n_sectors: S sectors per sensing ring.
        static_targets: targets never move.
        seed: seed of the numpy generator (reset positions, target turns).
    """

    def __init__(
        self,
        n_robots: int,
        n_targets: int,
        arena_radius: float = 5.0,
        sensor_range: float = 1.0,
        robot_max_speed: float = 0.1,
        target_max_speed: float = 0.075,
        p_turn: float = 0.05,
        n_sectors: int = 16,
        static_targets: bool = False,
        seed: int = 0,
    ) -> None:
        self.n_robots, self.n_targets, self.n_sectors = n_robots, n_targets, n_sectors
        self.arena_radius, self.sensor_range = arena_radius, sensor_range
        self.robot_max_speed, self.target_max_speed = robot_max_speed, target_max_speed
        self.p_turn, self.static_targets = p_turn, static_targets
        self.rng = np.random.default_rng(seed)
        self.robot_pos = np.zeros((n_robots, 2))
        self.robot_heading = np.zeros(n_robots)
        self.target_pos = np.zeros((n_targets, 2))
        self.target_heading = np.zeros(n_targets)
        self.target_speed = np.zeros(n_targets)
        self.count = 0

    def reset(self) -> np.ndarray:
        """Uniform positions in the disk, uniform headings; returns situations (R, 2S)."""

        def in_disk(n: int) -> np.ndarray:
            radius = self.arena_radius * np.sqrt(self.rng.random(n))
            angle = 2.0 * math.pi * self.rng.random(n)
            return np.stack((radius * np.cos(angle), radius * np.sin(angle)), axis=1)

        self.robot_pos = in_disk(self.n_robots)
        self.robot_heading = self.rng.uniform(-math.pi, math.pi, self.n_robots)
        self.target_pos = in_disk(self.n_targets)
        self.target_heading = self.rng.uniform(-math.pi, math.pi, self.n_targets)
        self.target_speed = self.target_max_speed * self.rng.random(self.n_targets)
        situations, observed = self.sense()
        self.count = int(observed.sum())
        return situations

    def set_state(self, robot_pos, robot_heading, target_pos, target_heading, target_speed) -> np.ndarray:
        """Place every agent exactly; returns situations (R, 2S)."""
        self.robot_pos = np.array(robot_pos, dtype=np.float64).reshape(self.n_robots, 2)
        self.robot_heading = np.array(robot_heading, dtype=np.float64).reshape(self.n_robots)
        self.target_pos = np.array(target_pos, dtype=np.float64).reshape(self.n_targets, 2)
        self.target_heading = np.array(target_heading, dtype=np.float64).reshape(self.n_targets)
        self.target_speed = np.array(target_speed, dtype=np.float64).reshape(self.n_targets)
        situations, observed = self.sense()
        self.count = int(observed.sum())
        return situations

    def _inside(self, pos: np.ndarray) -> np.ndarray:
        norm = math.hypot(pos[0], pos[1])
        return pos * (self.arena_radius / norm) if norm > self.arena_radius else pos

    def step(
        self, actions: np.ndarray, turns: Optional[np.ndarray] = None, new_headings: Optional[np.ndarray] = None
    ) -> tuple[np.ndarray, np.ndarray, int, int]:
        """One step.

        Args:
            actions: (R, 2) normalised actions (rotation / pi, forward / max speed).
            turns: (M,) bool, which targets turn (default: drawn with probability p_turn).
            new_headings: (M,) headings of the turning targets (default: drawn uniformly).

        Returns:
            situations (R, 2S), observed (M,) bool, count, reward in {-1, 0, 1}.
        """
        for r in range(self.n_robots):
            rotation = min(max(float(actions[r][0]), -1.0), 1.0) * math.pi
            forward = min(max(float(actions[r][1]), 0.0), 1.0) * self.robot_max_speed
            self.robot_heading[r] = wrap_angle(self.robot_heading[r] + rotation)
            moved = self.robot_pos[r] + forward * np.array(
                [math.cos(self.robot_heading[r]), math.sin(self.robot_heading[r])]
            )
            self.robot_pos[r] = self._inside(moved)

        if not self.static_targets:
            for m in range(self.n_targets):
                turn = self.rng.random() < self.p_turn if turns is None else bool(turns[m])
                if turn:
                    self.target_heading[m] = (
                        wrap_angle(2.0 * math.pi * self.rng.random())
                        if new_headings is None
                        else float(new_headings[m])
                    )
                heading = self.target_heading[m]
                unit = np.array([math.cos(heading), math.sin(heading)])
                pos = self.target_pos[m] + self.target_speed[m] * unit
                norm = math.hypot(pos[0], pos[1])
                if norm > self.arena_radius:  # bounce: mirror the overshoot and the heading
                    normal = pos / norm
                    pos = pos - 2.0 * (norm - self.arena_radius) * normal
                    mirrored = unit - 2.0 * float(unit @ normal) * normal
                    self.target_heading[m] = math.atan2(mirrored[1], mirrored[0])
                self.target_pos[m] = self._inside(pos)

        situations, observed = self.sense()
        count = int(observed.sum())
        reward = (count > self.count) - (count < self.count)
        self.count = count
        return situations, observed, count, reward

    def sense(self) -> tuple[np.ndarray, np.ndarray]:
        """Sensing rings (R, 2S): targets then robots; observed (M,) bool."""
        S = self.n_sectors
        situations = np.zeros((self.n_robots, 2 * S))
        observed = np.zeros(self.n_targets, dtype=bool)
        for r in range(self.n_robots):
            x, y = self.robot_pos[r]
            entities = [(self.target_pos[m], m, 0) for m in range(self.n_targets)]
            entities += [(self.robot_pos[o], None, S) for o in range(self.n_robots) if o != r]
            for position, target, column in entities:
                dx, dy = position[0] - x, position[1] - y
                distance = math.hypot(dx, dy)
                if distance > self.sensor_range:
                    continue
                if target is not None:
                    observed[target] = True
                bearing = (math.atan2(dy, dx) - self.robot_heading[r]) % (2.0 * math.pi)
                sector = min(max(int(math.floor(bearing * S / (2.0 * math.pi))), 0), S - 1)
                proximity = 1.0 - distance / self.sensor_range
                situations[r, column + sector] = max(situations[r, column + sector], proximity)
        return situations, observed
