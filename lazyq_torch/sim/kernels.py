"""The simulator's compiled sensing and motion (``sim/csrc/cmommt.c``, docs/design.md §8): the
library's ctypes signatures, the library itself, and the two calls that run a step and the
sensing of a CPU :class:`~lazyq_torch.sim.CMOMMT` in it.

The kernels compute the float32 operations of :mod:`lazyq_torch.sim.motion` and
:mod:`lazyq_torch.sim.sensing` in the same order, with the same counter-based uniforms, so a
trajectory is the same bit for bit with or without them (``tests/test_fast_paths.py``). Large
calls are split over threads (:func:`lazyq_torch.native.run_parallel`).
"""

from __future__ import annotations

import ctypes
import functools
import math
from pathlib import Path
from typing import Optional

import torch

from lazyq_torch import native
from lazyq_torch.sim.motion import TWO_PI
from lazyq_torch.sim.rng import STREAM_TARGET_NEW_HEADING, STREAM_TARGET_TURN, counter_prefix


_SIGNATURES = {
    "lq_sense": "i i i i i p p p p f f p p p p p",
    "lq_step_headings": "i i i p p p p p i u u i f p p f f",
    "lq_step_positions": "i i i i p p p p p i p p p p p p p p",
}
"""The functions of ``cmommt.c`` and their argument codes (:func:`lazyq_torch.native.declare`)."""


_LIBRARY = native.Library(
    "lazyq_cmommt",
    [Path(__file__).resolve().parent / "csrc" / "cmommt.c"],
    signatures=_SIGNATURES,
    fallback="the compiled simulator kernels are unavailable, using torch",
)

# The simulator's compiled sensing and motion (None where disabled or unbuildable: CMOMMT then
# runs in torch, with the same results) and its SIMD path.
library = _LIBRARY.get
simd_path = _LIBRARY.simd_path


def step(lib: ctypes.CDLL, sim, actions: torch.Tensor, threads: int = 1) -> tuple[torch.Tensor, ...]:
    """Advance ``sim`` (a CPU :class:`~lazyq_torch.sim.CMOMMT`) by one step of ``actions`` (E, R, 2)
    float32 in the kernels: the same float32 operations in the same order and the same
    counter-based uniforms as :meth:`CMOMMT.step <lazyq_torch.sim.CMOMMT.step>`, torch computing
    only the cos / sin of the headings (bit-identical trajectories, checked in
    tests/test_fast_paths.py).

    Sets the robots' and targets' state and ``t`` of ``sim``; returns its situations (E, R, 2S),
    observed (E, M), count (E,) and reward (E,) after the step (``sim.count`` is the count before).
    """
    E, R, M = sim.n_envs, sim.n_robots, sim.n_targets
    actions = actions.contiguous()
    robot_heading = torch.empty(E, R)
    forward = torch.empty(E, R)
    t = sim.t + 1
    move_targets = not sim.static_targets and M > 0
    target_heading = sim.target_heading.contiguous()
    turned_heading = torch.empty(E, M) if move_targets else target_heading
    prefixes = (
        (
            counter_prefix(sim.seed, STREAM_TARGET_TURN, sim.episode, t),
            counter_prefix(sim.seed, STREAM_TARGET_NEW_HEADING, sim.episode, t),
        )
        if move_targets
        else (0, 0)
    )
    pi, two_pi, _ = _float32_constants(sim.n_sectors)
    native.check(
        lib.lq_step_headings(
            E,
            R,
            M,
            actions.data_ptr(),
            sim.robot_heading.contiguous().data_ptr(),
            sim.robot_max_speed.data_ptr(),
            robot_heading.data_ptr(),
            forward.data_ptr(),
            int(move_targets),
            *prefixes,
            sim.env_offset,
            _float32(sim.p_turn),
            target_heading.data_ptr(),
            turned_heading.data_ptr(),
            pi,
            two_pi,
        ),
        "lq_step_headings",
    )
    robot_cos, robot_sin = robot_heading.cos(), robot_heading.sin()
    robot_pos = torch.empty(E, R, 2)
    if move_targets:
        target_cos, target_sin = turned_heading.cos(), turned_heading.sin()
        target_pos, target_heading_out = torch.empty(E, M, 2), torch.empty(E, M)
    else:
        target_cos = target_sin = target_pos = target_heading_out = turned_heading
    old_robot_pos, old_target_pos = sim.robot_pos.contiguous(), sim.target_pos.contiguous()
    target_speed = sim.target_speed.contiguous()
    args = (
        R,
        M,
        old_robot_pos.data_ptr(),
        robot_cos.data_ptr(),
        robot_sin.data_ptr(),
        forward.data_ptr(),
        robot_pos.data_ptr(),
        int(move_targets),
        old_target_pos.data_ptr(),
        turned_heading.data_ptr(),
        target_cos.data_ptr(),
        target_sin.data_ptr(),
        target_speed.data_ptr(),
        target_pos.data_ptr(),
        target_heading_out.data_ptr(),
        sim.arena_radius.data_ptr(),
    )

    def task(start: int, stop: int) -> None:
        native.check(lib.lq_step_positions(start, stop, *args), "lq_step_positions")

    native.run_parallel(task, E, 1 if E * (R + M) < 200_000 else threads)
    sim.t = t
    sim.robot_heading, sim.robot_pos = robot_heading, robot_pos
    if move_targets:
        sim.target_pos, sim.target_heading = target_pos, target_heading_out
    return sense(lib, sim, threads, previous_count=sim.count)


def sense(
    lib: ctypes.CDLL, sim, threads: Optional[int] = None, previous_count: Optional[torch.Tensor] = None
) -> tuple[torch.Tensor, ...]:
    """Situations (E, R, 2S) and observed (E, M) of ``sim`` (a CPU :class:`~lazyq_torch.sim.CMOMMT`)
    in the kernel, as :func:`lazyq_torch.sim.sensing.sense` computes them; with ``previous_count``
    (E,) also the count (E,) and the reward ``sign(count - previous_count)`` (E,)."""
    E, R, M, S = sim.n_envs, sim.n_robots, sim.n_targets, sim.n_sectors
    robot_pos = sim.robot_pos.contiguous()
    robot_heading = sim.robot_heading.contiguous()
    target_pos = sim.target_pos.contiguous()
    sensor_range = sim.sensor_range.contiguous()
    situations = torch.zeros(E, R, 2 * S)
    observed = torch.zeros(E, M, dtype=torch.bool)
    with_reward = previous_count is not None
    if with_reward:
        previous_count = previous_count.contiguous()
        count, reward = torch.empty(E, dtype=torch.int64), torch.empty(E, dtype=torch.int64)
        rewards = (previous_count.data_ptr(), count.data_ptr(), reward.data_ptr())
    else:
        rewards = (None, None, None)
    # Python floats become float32 scalars in the torch version's ops.
    _, two_pi, scale = _float32_constants(sim.n_sectors)
    args = (
        R,
        M,
        S,
        robot_pos.data_ptr(),
        robot_heading.data_ptr(),
        target_pos.data_ptr(),
        sensor_range.data_ptr(),
        two_pi,
        scale,
        situations.data_ptr(),
        observed.data_ptr(),
        *rewards,
    )

    def task(start: int, stop: int) -> None:
        native.check(lib.lq_sense(start, stop, *args), "lq_sense")

    work = E * R * (M + R)
    native.run_parallel(task, E, 1 if work < 200_000 else (threads or native.n_threads()))
    if with_reward:
        return situations, observed, count, reward
    return situations, observed


@functools.lru_cache(maxsize=None)
def _float32_constants(n_sectors: int) -> tuple[float, float, float]:
    """pi, 2 pi and S / (2 pi) as the float32 values torch's ops use for those Python floats."""
    values = torch.tensor([math.pi, TWO_PI, n_sectors / TWO_PI], dtype=torch.float32).tolist()
    return values[0], values[1], values[2]


@functools.lru_cache(maxsize=None)
def _float32(value: float) -> float:
    """``value`` rounded to float32, as torch's ops use a Python float."""
    return float(torch.tensor(value, dtype=torch.float32))
