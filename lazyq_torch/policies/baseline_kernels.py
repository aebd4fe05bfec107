"""The compiled decisions of the hand-written baselines (``policies/csrc/baselines.c``).

:class:`~lazyq_torch.policies.CenterOfGravityPolicy` and :class:`~lazyq_torch.policies.ACMOMMTPolicy`
call these on CPU when the library builds (:mod:`lazyq_torch.native`); their torch code is the
reference and the fallback (CUDA, no compiler, ``LAZYQ_KERNELS=0``). The kernels compute the
same float32 operations in the same order, sums included, so the actions are the same bit for
bit (``tests/test_baselines_fast.py``); the (E, R, R, M) "is another robot nearer" tensor of the
torch A-CMOMMT never exists: each robot checks only the robots it senses.
"""

from __future__ import annotations

import ctypes
import math
from pathlib import Path
from typing import Optional

import torch

from lazyq_torch import native
from lazyq_torch.policies.random import RandomPolicy
from lazyq_torch.sim.cmommt import CMOMMT, TWO_PI
from lazyq_torch.sim.rng import counter_prefix


_PARALLEL_WORK = 200_000
"""Robot-entity pairs of a call above which it is split over the threads (as the simulator's)."""


_SIGNATURES = {
    "lq_center_of_gravity": "i i i i p p p p p u i f p p f f p i",
    "lq_acmommt": "i i i i p p p p p u i f p p f f p",
}
"""The functions of ``baselines.c`` and their argument codes (:func:`lazyq_torch.native.declare`)."""


_LIBRARY = native.Library(
    "lazyq_baselines",
    [Path(__file__).resolve().parent / "csrc" / "baselines.c"],
    signatures=_SIGNATURES,
    fallback="the compiled baseline policies are unavailable, using torch",
)


library = _LIBRARY.get
"""The compiled baselines, built on first use; None when disabled or unbuildable."""


def usable(situations: torch.Tensor, sim: CMOMMT) -> Optional[ctypes.CDLL]:
    """The library when it can decide for ``sim``: on CPU, situations (E, R, D); else None."""
    if sim.device.type != "cpu" or tuple(situations.shape[:-1]) != (sim.n_envs, sim.n_robots):
        return None
    return library()


def _wander_step(
    situations: torch.Tensor, sim: CMOMMT, wander: RandomPolicy
) -> tuple[bool, int, float, Optional[torch.Tensor]]:
    """(in the kernel, hash prefix, p_change, held) of the wander policy's step.

    A :class:`RandomPolicy` with its default draws takes its step in the kernel: its draws
    ``sim.agent_uniform(stream, 3)`` from the hash state after (seed, stream, episode, t), and
    the actions it holds, None when it restarts (as :meth:`RandomPolicy.act` decides). Any other
    wander policy, and a :class:`RandomPolicy` at the first step after a masked reset (some
    environments draw afresh: :meth:`RandomPolicy.new_episodes`), acts in torch, and the kernel
    takes its actions as held ones that never change (p_change -1).
    """
    E, R = sim.n_envs, sim.n_robots
    if (
        type(wander) is RandomPolicy
        and getattr(wander, "max_rotation", 1.0) == 1.0
        and wander.new_episodes(sim) is None
    ):
        held = wander._held
        if held is None or held.shape != (E, R, 2) or sim.t == 0:
            held = None
        else:
            held = held.to("cpu", torch.float32).contiguous()
        return True, counter_prefix(sim.seed, wander.stream, sim.episode, sim.t), wander.p_change, held
    return False, 0, -1.0, wander.act(situations, sim).to("cpu", torch.float32).contiguous()


def _call(
    function, situations: torch.Tensor, sim: CMOMMT, per_robot: torch.Tensor, wander: RandomPolicy, extra: tuple = ()
) -> torch.Tensor:
    """Run ``function`` over the environments of ``sim``; ``per_robot`` is its (R,) or params
    argument, ``extra`` its arguments after the common ones. The wander policy's step is taken
    in the kernel too (:func:`_wander_step`)."""
    E, R, M = sim.n_envs, sim.n_robots, sim.n_targets
    robot_pos, robot_heading = sim.robot_pos.contiguous(), sim.robot_heading.contiguous()
    target_pos, sensor_range = sim.target_pos.contiguous(), sim.sensor_range.contiguous()
    in_kernel, prefix, p_change, held = _wander_step(situations, sim, wander)
    wander_actions, actions = torch.empty(E, R, 2), torch.empty(E, R, 2)
    args = (
        R,
        M,
        robot_pos.data_ptr(),
        robot_heading.data_ptr(),
        target_pos.data_ptr(),
        sensor_range.data_ptr(),
        per_robot.data_ptr(),
        prefix,
        sim.env_offset,
        p_change,
        None if held is None else held.data_ptr(),
        wander_actions.data_ptr(),
        math.pi,
        TWO_PI,
        actions.data_ptr(),
        *extra,
    )

    def task(start: int, stop: int) -> None:
        native.check(function(start, stop, *args), function.__name__)

    work = E * R * (M + R)
    native.run_parallel(task, E, 1 if work < _PARALLEL_WORK else native.n_threads())
    if in_kernel:
        wander._hold(wander_actions, sim)  # what its act would hold now
    return actions


def center_of_gravity(
    lib: ctypes.CDLL, situations: torch.Tensor, sim: CMOMMT, wander: RandomPolicy, full_speed: bool = False
) -> torch.Tensor:
    """:meth:`CenterOfGravityPolicy.act <lazyq_torch.policies.CenterOfGravityPolicy.act>` in the kernel.

    Args:
        lib: :func:`usable`'s library.
        situations: (E, R, D) (only for a wander policy that acts in torch).
        sim: the simulator (CPU).
        wander: the policy's wandering :class:`RandomPolicy` (robots that sense no target); it
            takes its step here, as its ``act(situations, sim)`` would.
        full_speed: move at full speed towards the centroid (``approach="full_speed"``) instead
            of at most the distance to it.

    Returns:
        actions (E, R, 2) float32.
    """
    return _call(
        lib.lq_center_of_gravity, situations, sim, sim.robot_max_speed.contiguous(), wander, (int(bool(full_speed)),)
    )


def acmommt(
    lib: ctypes.CDLL, situations: torch.Tensor, sim: CMOMMT, wander: RandomPolicy, params: torch.Tensor
) -> torch.Tensor:
    """:meth:`ACMOMMTPolicy.act <lazyq_torch.policies.ACMOMMTPolicy.act>` in the kernel.

    Args:
        lib: :func:`usable`'s library.
        situations: (E, R, D) (only for a wander policy that acts in torch).
        sim: the simulator (CPU).
        wander: the policy's wandering :class:`RandomPolicy` (robots that sense nothing).
        params: (7,) float32 (target_repel_until, target_full_from, target_full_from -
            target_repel_until, robot_full_until, robot_zero_at - robot_full_until, robot_weight,
            shared_target_weight): the Python floats of the torch formulas as the float32 values
            their ops use.

    Returns:
        actions (E, R, 2) float32.
    """
    return _call(lib.lq_acmommt, situations, sim, params, wander)


__all__ = ["acmommt", "center_of_gravity", "library", "usable"]
