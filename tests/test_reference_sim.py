"""The batched simulator against the plain per-environment reference of ``bench_sim.py``.

``benchmarks/reference_numpy_sim.py`` is the paper read literally: numpy arrays, Python loops
over robots and targets, float64. From identical states (``CMOMMT.set_state``) and identical
actions both must agree on every step: positions and headings up to float32 rounding, sensing
rings up to rounding, observation, count and reward exactly. Target turns come from different
generators, so the check runs with ``p_turn = 0`` (targets go straight and bounce off the wall).
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from lazyq_torch.sim import CMOMMT

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "reference_numpy_sim.py"
_spec = importlib.util.spec_from_file_location("reference_numpy_sim", _PATH)
reference_numpy_sim = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(reference_numpy_sim)
ReferenceCMOMMT = reference_numpy_sim.ReferenceCMOMMT

E, R, M = 4, 5, 7


def angle_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs((a - b + math.pi) % (2 * math.pi) - math.pi)


@pytest.mark.parametrize("arena_radius, static_targets", [(1.5, False), (3.0, False), (1.5, True)])
def test_reference_and_batched_simulator_agree_step_by_step(arena_radius, static_targets):
    generator = torch.Generator().manual_seed(int(arena_radius * 10) + static_targets)
    sim = CMOMMT(E, R, M, arena_radius=arena_radius, p_turn=0.0, static_targets=static_targets, seed=3)
    sim.reset()
    # Some targets start at the wall heading out, so bounces happen within the few steps.
    angle = torch.rand(E, M, generator=generator) * 2 * math.pi
    radius = torch.where(
        torch.arange(M) < 3,
        torch.full((E, M), arena_radius - 0.01),
        arena_radius * torch.rand(E, M, generator=generator).sqrt(),
    )
    target_pos = torch.stack((radius * angle.cos(), radius * angle.sin()), dim=-1)
    target_heading = torch.where(torch.arange(M) < 3, angle + 0.3, (torch.rand(E, M, generator=generator) - 0.5) * 6)
    target_heading = torch.remainder(target_heading + math.pi, 2 * math.pi) - math.pi
    target_speed = 0.075 * torch.rand(E, M, generator=generator)
    situations = sim.set_state(target_pos=target_pos, target_heading=target_heading, target_speed=target_speed)
    references = []
    for e in range(E):
        reference = ReferenceCMOMMT(R, M, arena_radius=arena_radius, p_turn=0.0, static_targets=static_targets)
        start = reference.set_state(
            sim.robot_pos[e].double().numpy(),
            sim.robot_heading[e].double().numpy(),
            sim.target_pos[e].double().numpy(),
            sim.target_heading[e].double().numpy(),
            sim.target_speed[e].double().numpy(),
        )
        np.testing.assert_allclose(start, situations[e].numpy(), atol=1e-5)
        references.append(reference)

    bounces = 0
    for t in range(12):
        actions = torch.rand(E, R, 2, generator=generator) * torch.tensor([2.4, 1.4]) - torch.tensor([1.2, 0.2])
        result = sim.step(actions)
        for e, reference in enumerate(references):
            was_outward = reference.target_heading.copy()
            situations_e, observed_e, count_e, reward_e = reference.step(actions[e].double().numpy())
            bounces += int((angle_difference(was_outward, reference.target_heading) > 1e-6).sum())
            where = f"step {t}, env {e}"
            np.testing.assert_allclose(sim.robot_pos[e].numpy(), reference.robot_pos, atol=2e-5, err_msg=where)
            assert angle_difference(sim.robot_heading[e].double().numpy(), reference.robot_heading).max() < 2e-5, where
            np.testing.assert_allclose(sim.target_pos[e].numpy(), reference.target_pos, atol=2e-5, err_msg=where)
            heading_error = angle_difference(sim.target_heading[e].double().numpy(), reference.target_heading)
            assert heading_error.max() < 2e-5, where
            np.testing.assert_allclose(result.situations[e].numpy(), situations_e, atol=1e-4, err_msg=where)
            assert result.observed[e].tolist() == observed_e.tolist(), where
            assert int(result.count[e]) == count_e and int(result.reward[e]) == reward_e, where
    assert static_targets or bounces > 0  # the bounce branch was exercised


def test_reference_runs_alone_with_random_turns():
    reference = ReferenceCMOMMT(3, 4, p_turn=0.5, seed=1)
    situations = reference.reset()
    assert situations.shape == (3, 32)
    for _ in range(5):
        situations, observed, count, reward = reference.step(np.full((3, 2), 0.5))
    assert situations.shape == (3, 32) and observed.shape == (4,) and reward in (-1, 0, 1)
    assert (np.hypot(*reference.target_pos.T) <= 5.0 + 1e-9).all()
