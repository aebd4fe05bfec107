"""Batched CMOMMT world (docs/design.md §2; paper section 3).

E environments x R robots x M targets, every quantity one tensor with the leading
environment dimension, no Python loop over environments, robots or targets.

:class:`CMOMMT` holds the state and its checks, draws the random numbers, resets episodes and
steps; how agents move is :mod:`lazyq_torch.sim.motion`, what robots sense
:mod:`lazyq_torch.sim.sensing`, and the compiled kernels that do both on CPU
:mod:`lazyq_torch.sim.kernels` (their :func:`library` and :func:`simd_path` are re-exported here).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Union

import torch

from lazyq_torch.checks import all_finite, check_device
from lazyq_torch.native import torch_threads
from lazyq_torch.sim import kernels, motion, sensing
from lazyq_torch.sim.kernels import library, simd_path
from lazyq_torch.sim.motion import TWO_PI, wrap_angle
from lazyq_torch.sim.rng import (
    STREAM_POLICY_BASE,
    STREAM_ROBOT_ANGLE,
    STREAM_ROBOT_HEADING,
    STREAM_ROBOT_RADIUS,
    STREAM_TARGET_ANGLE,
    STREAM_TARGET_HEADING,
    STREAM_TARGET_NEW_HEADING,
    STREAM_TARGET_RADIUS,
    STREAM_TARGET_SPEED,
    STREAM_TARGET_TURN,
    counter_uniform,
)

TensorLike = Union[float, int, torch.Tensor]

__all__ = ["CMOMMT", "STREAM_POLICY_BASE", "TWO_PI", "StepResult", "library", "simd_path", "wrap_angle"]


@dataclass
class StepResult:
    """What one :meth:`CMOMMT.step` returns.

    Attributes:
        situations: (E, R, 2S) float32 sensing rings after the step (targets ring, robots ring).
        observed: (E, M) bool, target observed by at least one robot.
        count: (E,) int64, number of observed targets.
        reward: (E,) int64 in {-1, 0, 1}, the team reward ``sign(count_t - count_{t-1})``.
    """

    situations: torch.Tensor
    observed: torch.Tensor
    count: torch.Tensor
    reward: torch.Tensor


class CMOMMT:
    """Cooperative multi-robot observation of multiple moving targets, batched.

    Robots and targets are points in a disk of radius ``arena_radius`` centred at 0. Each step
    robots rotate then move, targets move (keeping their own fixed speed, turning to a new
    uniform heading with probability ``p_turn``), then sensing, observation and reward are
    computed. At the wall robots stop (projected back onto the disk) and targets are reflected
    (position mirrored inside, heading mirrored about the wall normal).

    Args:
        n_envs: E, number of independent environments.
        n_robots: R robots per environment.
        n_targets: M targets per environment (0 allowed).
        arena_radius: float, or a tensor (E,) of per-environment radii (batches a sweep over
            arena sizes into the E dimension).
        sensor_range: float or tensor (R,) (heterogeneous teams).
        robot_max_speed: float or tensor (R,), arena units per step.
        target_max_speed: target speeds are uniform in [0, target_max_speed] at reset.
        p_turn: per-step probability that a target draws a new uniform heading.
        n_sectors: S, sectors per sensing ring; situations have 2S components.
        static_targets: targets never move (the paper's Fig. 9 exploration).
        device: device of every tensor.
        seed: seed of the counter-based generator.
        env_offset: global index of environment 0; environment ``e`` draws the random numbers of
            global environment ``env_offset + e``, so a batch can be split into chunks that
            reproduce the unsplit run exactly.
        allow_fast_targets: allow targets faster than the slowest robot (the task assumes
            targets are slower; refused by default).

    Example:
        >>> sim = CMOMMT(n_envs=2, n_robots=3, n_targets=4, seed=0)
        >>> sim.reset().shape
        torch.Size([2, 3, 32])
        >>> sim.step(torch.zeros(2, 3, 2)).count.shape
        torch.Size([2])
    """

    def __init__(
        self,
        n_envs: int,
        n_robots: int,
        n_targets: int,
        arena_radius: TensorLike = 5.0,
        sensor_range: TensorLike = 1.0,
        robot_max_speed: TensorLike = 0.1,
        target_max_speed: float = 0.075,
        p_turn: float = 0.05,
        n_sectors: int = 16,
        static_targets: bool = False,
        device: Union[str, torch.device] = "cpu",
        seed: int = 0,
        env_offset: int = 0,
        allow_fast_targets: bool = False,
    ) -> None:
        self.device = torch.device(device)
        _check_int("n_envs", n_envs, 1)
        _check_int("n_robots", n_robots, 1)
        _check_int("n_targets", n_targets, 0)
        _check_int("n_sectors", n_sectors, 1)
        _check_int("env_offset", env_offset, 0)
        self.n_envs, self.n_robots, self.n_targets = int(n_envs), int(n_robots), int(n_targets)
        self.n_sectors = int(n_sectors)
        self.arena_radius = self._per("arena_radius", arena_radius, self.n_envs, "E = n_envs")
        self.sensor_range = self._per("sensor_range", sensor_range, self.n_robots, "R = n_robots")
        self.robot_max_speed = self._per("robot_max_speed", robot_max_speed, self.n_robots, "R = n_robots")
        if not (self.arena_radius > 0).all():
            raise ValueError(f"arena_radius must be > 0, got {arena_radius}")
        if not (self.sensor_range > 0).all():
            raise ValueError(f"sensor_range must be > 0, got {sensor_range}")
        if not (self.robot_max_speed >= 0).all():
            raise ValueError(f"robot_max_speed must be >= 0, got {robot_max_speed}")
        if not (math.isfinite(target_max_speed) and target_max_speed >= 0):
            raise ValueError(f"target_max_speed must be >= 0, got {target_max_speed}")
        if not allow_fast_targets and target_max_speed > float(self.robot_max_speed.min()):
            raise ValueError(
                f"target_max_speed={target_max_speed} must be <= robot_max_speed="
                f"{float(self.robot_max_speed.min()):.6g} (targets slower than robots, paper section 3);"
                " pass allow_fast_targets=True to lift this"
            )
        if not (0.0 <= p_turn <= 1.0):
            raise ValueError(f"p_turn must be in [0, 1], got {p_turn}")
        self.target_max_speed = float(target_max_speed)
        self.p_turn = float(p_turn)
        self.static_targets = bool(static_targets)
        self.seed = int(seed)
        self.env_offset = int(env_offset)
        self.allow_fast_targets = bool(allow_fast_targets)

        E, R, M = self.n_envs, self.n_robots, self.n_targets
        self._env_ids = torch.arange(E, device=self.device, dtype=torch.int64) + self.env_offset
        self._robot_ids = torch.arange(R, device=self.device, dtype=torch.int64)
        self._target_ids = torch.arange(M, device=self.device, dtype=torch.int64)
        self._self_mask = torch.eye(R, dtype=torch.bool, device=self.device)
        self.robot_pos = torch.zeros(E, R, 2, device=self.device)
        self.robot_heading = torch.zeros(E, R, device=self.device)
        self.target_pos = torch.zeros(E, M, 2, device=self.device)
        self.target_heading = torch.zeros(E, M, device=self.device)
        self.target_speed = torch.zeros(E, M, device=self.device)
        self.observed = torch.zeros(E, M, dtype=torch.bool, device=self.device)
        self.count = torch.zeros(E, dtype=torch.int64, device=self.device)
        self.t = 0  # steps since the last reset
        self.episode = -1  # number of resets since the seed was set, minus one
        # Episode of each environment: a full reset sets them all to ``episode``, reset(mask=...)
        # advances the selected ones only.
        self.env_episode = torch.full((E,), -1, dtype=torch.int64, device=self.device)

    # ------------------------------------------------------------------ configuration
    def _per(self, name: str, value: TensorLike, n: int, what: str) -> torch.Tensor:
        t = torch.as_tensor(value, dtype=torch.float32).to(self.device)
        if t.ndim == 0:
            t = t.expand(n).clone()
        if t.shape != (n,):
            raise ValueError(f"{name} must be a float or a tensor of shape ({n},) [{what}], got shape {tuple(t.shape)}")
        if not all_finite(t):
            raise ValueError(f"{name} must be finite, got {value}")
        return t

    def config(self) -> dict:
        """The constructor arguments as plain Python values (for metadata and logs)."""

        def plain(t: torch.Tensor):
            values = t.tolist()
            return values[0] if all(v == values[0] for v in values) else values

        return {
            "n_envs": self.n_envs,
            "n_robots": self.n_robots,
            "n_targets": self.n_targets,
            "arena_radius": plain(self.arena_radius),
            "sensor_range": plain(self.sensor_range),
            "robot_max_speed": plain(self.robot_max_speed),
            "target_max_speed": self.target_max_speed,
            "p_turn": self.p_turn,
            "n_sectors": self.n_sectors,
            "static_targets": self.static_targets,
            "seed": self.seed,
            "env_offset": self.env_offset,
        }

    @property
    def situation_dim(self) -> int:
        """D = 2S: the targets ring then the robots ring."""
        return 2 * self.n_sectors

    # ------------------------------------------------------------------ randomness
    def _uniform(self, stream: int, agent_ids: torch.Tensor, draw: int = 0) -> torch.Tensor:
        """(E, len(agent_ids)) uniforms for the current episode and step."""
        return counter_uniform(
            self.seed,
            stream,
            self.episode,
            self.t,
            self._env_ids[:, None],
            agent_ids[None, :],
            draw,
            device=self.device,
        )

    def agent_uniform(self, stream: int, n: int = 1) -> torch.Tensor:
        """(E, R, n) uniforms in [0, 1) for policies, batch-independent like the world's own draws.

        Args:
            stream: a policy's stream id (>= ``STREAM_POLICY_BASE`` keeps it apart from the world's).
            n: draws per robot.
        """
        draws = torch.arange(n, device=self.device, dtype=torch.int64)
        return counter_uniform(
            self.seed,
            stream,
            self.episode,
            self.t,
            self._env_ids[:, None, None],
            self._robot_ids[None, :, None],
            draws[None, None, :],
            device=self.device,
        )

    # ------------------------------------------------------------------ episode
    def reset(self, seed: Optional[int] = None, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Place robots and targets uniformly in the disk, with uniform headings.

        The initial state of environment ``e`` in episode ``k`` is a function of ``(seed, k,
        env_offset + e)`` alone: resetting it by ``mask`` gives, bit for bit, the state that a
        full reset of any batch with the same seed gives it in episode ``k``.

        Args:
            seed: new seed (a full reset, to episode 0); ``None`` starts the next episode of the
                current seed, numbered after every episode any environment has had.
            mask: (E,) or (E, 1) bool (TorchRL's ``"_reset"``), the environments to reset; each
                selected one starts its next episode (``env_episode[e] + 1``), the others keep
                their state. The step counter ``t`` and the random streams of the dynamics and
                policies (keyed by ``episode`` and ``t``) stay those of the batch. A mask that
                selects every environment is a full reset; ``None`` resets every environment.

        Returns:
            situations (E, R, 2S) of every environment.
        """
        if mask is not None:
            mask = torch.as_tensor(mask, device=self.device)
            if mask.dtype != torch.bool or mask.shape not in ((self.n_envs,), (self.n_envs, 1)):
                raise ValueError(
                    f"mask must be a bool tensor of shape ({self.n_envs},) or ({self.n_envs}, 1), "
                    f"got {mask.dtype} {tuple(mask.shape)}"
                )
            if seed is not None:
                raise ValueError("seed reseeds the whole batch: call reset(seed=...) without a mask")
            mask = mask.reshape(self.n_envs)
            if not bool(mask.all()):
                return self._reset_some(mask)
        if seed is not None:
            self.seed = int(seed)
            self.episode = 0
        else:
            self.episode = max(self.episode, int(self.env_episode.max())) + 1
        self.t = 0
        self.env_episode = torch.full((self.n_envs,), self.episode, dtype=torch.int64, device=self.device)
        state = self._initial_state(self.episode)
        (self.robot_pos, self.robot_heading, self.target_pos, self.target_heading, self.target_speed) = state
        situations, self.observed = self._sense()
        self.count = self.observed.sum(-1)
        return situations

    def _reset_some(self, mask: torch.Tensor) -> torch.Tensor:
        """Reset the environments of ``mask`` (E,) bool to their next episode (see :meth:`reset`)."""
        if self.episode < 0:
            self.episode = 0  # steps before the first full reset draw from episode 0, as after set_state
        self.env_episode = torch.where(mask, self.env_episode + 1, self.env_episode)
        state = self._initial_state(self.env_episode[:, None])
        current = (self.robot_pos, self.robot_heading, self.target_pos, self.target_heading, self.target_speed)
        merged = []
        for new, old in zip(state, current):
            selected = mask.view(-1, *([1] * (new.ndim - 1)))
            merged.append(torch.where(selected, new, old))
        (self.robot_pos, self.robot_heading, self.target_pos, self.target_heading, self.target_speed) = merged
        situations, self.observed = self._sense()
        self.count = self.observed.sum(-1)
        return situations

    def _initial_state(self, episode: Union[int, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """Initial robot_pos, robot_heading, target_pos, target_heading, target_speed of every
        environment for ``episode`` (an int, or (E, 1) int64 per environment); the draws of
        step 0 of that episode, the same for an int and a tensor of equal values."""

        def uniform(stream: int, agent_ids: torch.Tensor) -> torch.Tensor:
            return counter_uniform(
                self.seed, stream, episode, 0, self._env_ids[:, None], agent_ids[None, :], 0, device=self.device
            )

        def in_disk(stream_r: int, stream_a: int, agent_ids: torch.Tensor) -> torch.Tensor:
            radius = self.arena_radius[:, None] * uniform(stream_r, agent_ids).sqrt()
            angle = TWO_PI * uniform(stream_a, agent_ids)
            return torch.stack((radius * angle.cos(), radius * angle.sin()), dim=-1)

        robot_pos = in_disk(STREAM_ROBOT_RADIUS, STREAM_ROBOT_ANGLE, self._robot_ids)
        robot_heading = wrap_angle(TWO_PI * uniform(STREAM_ROBOT_HEADING, self._robot_ids))
        target_pos = in_disk(STREAM_TARGET_RADIUS, STREAM_TARGET_ANGLE, self._target_ids)
        target_heading = wrap_angle(TWO_PI * uniform(STREAM_TARGET_HEADING, self._target_ids))
        target_speed = self.target_max_speed * uniform(STREAM_TARGET_SPEED, self._target_ids)
        return robot_pos, robot_heading, target_pos, target_heading, target_speed

    def set_state(
        self,
        robot_pos: Optional[torch.Tensor] = None,
        robot_heading: Optional[torch.Tensor] = None,
        target_pos: Optional[torch.Tensor] = None,
        target_heading: Optional[torch.Tensor] = None,
        target_speed: Optional[torch.Tensor] = None,
    ) -> torch.Tensor:
        """Place agents exactly (tests, notebooks); each argument broadcasts to its state shape.

        The count is recomputed, so the next reward is relative to the placed state.

        Returns:
            situations (E, R, 2S) of the new state.
        """
        shapes = {
            "robot_pos": (self.n_envs, self.n_robots, 2),
            "robot_heading": (self.n_envs, self.n_robots),
            "target_pos": (self.n_envs, self.n_targets, 2),
            "target_heading": (self.n_envs, self.n_targets),
            "target_speed": (self.n_envs, self.n_targets),
        }
        values = dict(
            robot_pos=robot_pos,
            robot_heading=robot_heading,
            target_pos=target_pos,
            target_heading=target_heading,
            target_speed=target_speed,
        )
        for name, value in values.items():
            if value is None:
                continue
            value = torch.as_tensor(value, dtype=torch.float32).to(self.device)
            try:
                value = value.expand(shapes[name]).clone()
            except RuntimeError as err:
                raise ValueError(f"{name} must broadcast to shape {shapes[name]}, got {tuple(value.shape)}") from err
            if not all_finite(value):
                raise ValueError(f"{name} must be finite")
            setattr(self, name, value)
        if self.episode < 0:
            self.episode = 0
        situations, self.observed = self._sense()
        self.count = self.observed.sum(-1)
        return situations

    def step(self, actions: torch.Tensor) -> StepResult:
        """Advance every environment by one step.

        Args:
            actions: (E, R, 2) normalised actions: ``[..., 0]`` rotation / pi, clipped to
                [-1, 1]; ``[..., 1]`` forward / robot_max_speed, clipped to [0, 1]. Values outside
                those ranges are clipped (documented behaviour), non-finite values are refused.

        Returns:
            :class:`StepResult`.
        """
        if isinstance(actions, torch.Tensor):
            check_device(actions, "actions")
        actions = torch.as_tensor(actions, device=self.device)
        expected = (self.n_envs, self.n_robots, 2)
        if tuple(actions.shape) != expected:
            raise ValueError(f"actions must have shape (E, R, 2) = {expected}, got {tuple(actions.shape)}")
        actions = actions.to(torch.float32)
        if not all_finite(actions):
            raise ValueError("actions must be finite (got NaN or inf)")
        lib = library() if self.device.type == "cpu" else None
        if lib is not None:
            # The kernels split large steps over the threads themselves; torch's few small ops
            # here run on one (two OpenMP threads stall when another process holds a core).
            threads = torch.get_num_threads()
            with torch_threads(1 if threads > 1 else None):
                situations, observed, count, reward = kernels.step(lib, self, actions, threads)
        else:
            self.robot_pos, self.robot_heading = motion.move_robots(
                self.robot_pos, self.robot_heading, actions, self.robot_max_speed, self.arena_radius
            )
            self.t += 1
            if not self.static_targets and self.n_targets > 0:
                self._move_targets()
            situations, observed = self._sense()
            count = observed.sum(-1)
            reward = torch.sign(count - self.count)
        self.observed, self.count = observed, count
        return StepResult(situations=situations, observed=observed, count=count, reward=reward)

    def situations(self) -> torch.Tensor:
        """Situations (E, R, 2S) of the current state."""
        return self._sense()[0]

    # ------------------------------------------------------------------ dynamics
    def _project_inside(self, pos: torch.Tensor) -> torch.Tensor:
        return motion.project_inside(pos, self.arena_radius)

    def _move_targets(self) -> None:
        turn = self._uniform(STREAM_TARGET_TURN, self._target_ids) < self.p_turn
        new_heading = wrap_angle(TWO_PI * self._uniform(STREAM_TARGET_NEW_HEADING, self._target_ids))
        self.target_pos, self.target_heading = motion.move_targets(
            self.target_pos, self.target_heading, self.target_speed, self.arena_radius, turn, new_heading
        )

    # ------------------------------------------------------------------ sensing
    def target_offsets(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """World-frame offsets from each robot to each target.

        Returns:
            offsets (E, R, M, 2), distances (E, R, M), sensed (E, R, M) bool (distance <= range).
        """
        return sensing.target_offsets(self.robot_pos, self.target_pos, self.sensor_range)

    def robot_offsets(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """World-frame offsets from each robot (dim 1) to each other robot (dim 2).

        Returns:
            offsets (E, R, R, 2), distances (E, R, R), sensed (E, R, R) bool, False on the
            diagonal (a robot never senses itself).
        """
        return sensing.robot_offsets(self.robot_pos, self.sensor_range, self._self_mask)

    def _sense(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Situations (E, R, 2S) and observed (E, M): the compiled kernel on CPU, else torch.

        Both compute the same float32 operations in the same order (checked bit for bit in
        tests/test_fast_paths.py).
        """
        if self.device.type == "cpu":
            lib = library()
            if lib is not None:
                return kernels.sense(lib, self)
        return self._sense_torch()

    def _sense_torch(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Situations (E, R, 2S) and observed (E, M) with torch ops (any device)."""
        return sensing.sense(
            self.robot_pos, self.robot_heading, self.target_pos, self.sensor_range, self._self_mask, self.n_sectors
        )


def _check_int(name: str, value, minimum: int) -> None:
    if isinstance(value, bool) or int(value) != value or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
