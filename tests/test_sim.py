"""The batched CMOMMT world against hand-placed configurations and brute-force references."""

from __future__ import annotations

import math

import pytest
import torch

from lazyq_torch.sim import CMOMMT, counter_uniform, performance

S = 16
SECTOR = 2 * math.pi / S


def world(device, n_envs=1, n_robots=1, n_targets=1, **kw) -> CMOMMT:
    sim = CMOMMT(n_envs, n_robots, n_targets, device=device, **kw)
    sim.reset()
    return sim


def polar(distance: float, bearing: float) -> list[float]:
    return [distance * math.cos(bearing), distance * math.sin(bearing)]


@pytest.mark.parametrize("sector", [0, 3, 8, 15])
def test_target_lands_in_its_sector_with_its_proximity(device, sector):
    sim = world(device)
    bearing = (sector + 0.5) * SECTOR
    situation = sim.set_state(robot_pos=[[[0.0, 0.0]]], robot_heading=[[0.0]], target_pos=[[polar(0.25, bearing)]])
    ring = situation[0, 0, :S]
    expected = torch.zeros(S, device=device)
    expected[sector] = 1 - 0.25 / 1.0
    torch.testing.assert_close(ring, expected)
    assert situation[0, 0, S:].abs().sum() == 0  # robots ring empty


def test_nearest_of_two_targets_in_a_sector_wins(device):
    sim = world(device, n_targets=2)
    bearing = 2.5 * SECTOR
    situation = sim.set_state(
        robot_pos=[[[1.0, 1.0]]],
        robot_heading=[[0.0]],
        target_pos=[
            [
                [1.0 + 0.8 * math.cos(bearing), 1.0 + 0.8 * math.sin(bearing)],
                [1.0 + 0.3 * math.cos(bearing), 1.0 + 0.3 * math.sin(bearing)],
            ]
        ],
    )
    assert situation[0, 0, 2].item() == pytest.approx(0.7, abs=1e-6)
    assert (situation[0, 0, :S] > 0).sum() == 1


def test_heading_rotates_the_ring(device):
    sim = world(device)
    sim.set_state(robot_pos=[[[0.0, 0.0]]], target_pos=[[polar(0.5, 4.5 * SECTOR)]])
    unrotated = sim.set_state(robot_heading=[[0.0]])[0, 0, :S]
    rotated = sim.set_state(robot_heading=[[3 * SECTOR]])[0, 0, :S]
    assert unrotated.argmax() == 4
    assert rotated.argmax() == 1  # the target is 3 sectors further clockwise relative to the heading
    torch.testing.assert_close(torch.roll(rotated, 3), unrotated)


def test_robot_never_senses_itself_and_senses_others_in_ring_two(device):
    sim = world(device, n_robots=2, n_targets=0)
    situation = sim.set_state(robot_pos=[[[0.0, 0.0], polar(0.5, 8.5 * SECTOR)]], robot_heading=[[0.0, 0.0]])
    # robot 0 sees robot 1 in sector 8 of ring two; robot 1 sees robot 0 in the opposite sector 0
    assert situation[0, 0, S + 8].item() == pytest.approx(0.5, abs=1e-6)
    assert situation[0, 1, S + 0].item() == pytest.approx(0.5, abs=1e-6)
    assert (situation[0, 0, S:] > 0).sum() == 1 and (situation[0, 1, S:] > 0).sum() == 1
    assert situation[..., :S].abs().sum() == 0


def test_out_of_range_is_zero_and_in_range_is_observed(device):
    sim = world(device, n_targets=2)
    situation = sim.set_state(
        robot_pos=[[[0.0, 0.0]]], robot_heading=[[0.0]], target_pos=[[polar(1.2, 0.1), polar(0.9, 0.1)]]
    )
    assert situation[0, 0, 0].item() == pytest.approx(0.1, abs=1e-5)
    assert sim.observed.tolist() == [[False, True]] and sim.count.tolist() == [1]


def brute_force_observed(sim: CMOMMT) -> torch.Tensor:
    E, R, M = sim.n_envs, sim.n_robots, sim.n_targets
    observed = torch.zeros(E, M, dtype=torch.bool)
    robots, targets, ranges = sim.robot_pos.cpu().tolist(), sim.target_pos.cpu().tolist(), sim.sensor_range.tolist()
    for e in range(E):
        for m in range(M):
            observed[e, m] = any(math.dist(robots[e][r], targets[e][m]) <= ranges[r] for r in range(R))
    return observed


def test_observed_count_and_reward_against_brute_force(device):
    sim = world(device, n_envs=6, n_robots=4, n_targets=7, arena_radius=2.0, seed=3)
    previous = sim.count.clone()
    actions = torch.rand(40, 6, 4, 2, generator=torch.Generator().manual_seed(0)).to(device)
    for a in actions:
        result = sim.step(a)
        expected = brute_force_observed(sim)
        assert torch.equal(result.observed.cpu(), expected)
        assert torch.equal(result.count.cpu(), expected.sum(-1))
        assert torch.equal(result.reward, torch.sign(result.count - previous))
        assert set(result.reward.tolist()) <= {-1, 0, 1}
        previous = result.count.clone()


def test_heterogeneous_sensor_ranges_are_honoured(device):
    sim = world(device, n_robots=2, n_targets=2, sensor_range=torch.tensor([0.5, 2.0]))
    situation = sim.set_state(
        robot_pos=[[[0.0, 0.0], [3.5, 0.0]]], robot_heading=[[0.0, 0.0]], target_pos=[[[1.0, 0.0], [3.5, 1.5]]]
    )
    assert sim.observed.tolist() == [[False, True]]
    assert situation[0, 0, :S].abs().sum() == 0  # 1.0 away, beyond robot 0's 0.5
    assert situation[0, 1, :S].max().item() == pytest.approx(1 - 1.5 / 2.0, abs=1e-6)
    assert torch.equal(brute_force_observed(sim), sim.observed.cpu())


def test_everything_stays_in_the_disk_and_speeds_are_bounded(device):
    speeds = torch.tensor([0.1, 0.05, 0.2])
    sim = world(
        device,
        n_envs=20,
        n_robots=3,
        n_targets=5,
        arena_radius=1.5,
        robot_max_speed=speeds,
        target_max_speed=0.05,
        p_turn=0.2,
        seed=1,
    )
    speed0 = sim.target_speed.clone()
    gen = torch.Generator().manual_seed(1)
    for _ in range(300):
        robot_before, target_before = sim.robot_pos.clone(), sim.target_pos.clone()
        # out-of-range actions are clipped (documented): rotation beyond pi, negative and >1 forward
        actions = (torch.rand(20, 3, 2, generator=gen) * 6 - 3).to(device)
        sim.step(actions)
        assert (torch.linalg.vector_norm(sim.robot_pos, dim=-1) <= 1.5 + 1e-5).all()
        assert (torch.linalg.vector_norm(sim.target_pos, dim=-1) <= 1.5 + 1e-5).all()
        robot_moved = torch.linalg.vector_norm(sim.robot_pos - robot_before, dim=-1)
        assert (robot_moved <= speeds.to(device) + 1e-5).all()
        target_moved = torch.linalg.vector_norm(sim.target_pos - target_before, dim=-1)
        assert (target_moved <= speed0 + 1e-5).all()
    assert torch.equal(sim.target_speed, speed0)  # targets keep their own speeds
    assert (speed0 <= 0.05).all() and (speed0 >= 0).all()


def test_targets_move_at_their_own_speed_away_from_the_wall(device):
    sim = world(device, n_envs=1, n_robots=1, n_targets=3, arena_radius=50.0, p_turn=0.5, seed=2)
    sim.set_state(target_pos=torch.zeros(1, 3, 2))
    for _ in range(20):
        before = sim.target_pos.clone()
        sim.step(torch.zeros(1, 1, 2, device=device))
        moved = torch.linalg.vector_norm(sim.target_pos - before, dim=-1)
        torch.testing.assert_close(moved, sim.target_speed, atol=1e-5, rtol=1e-4)


def test_targets_reflect_at_the_wall(device):
    sim = world(device, n_targets=1, arena_radius=1.0, p_turn=0.0)
    sim.set_state(target_pos=[[[0.98, 0.0]]], target_heading=[[0.0]], target_speed=[[0.05]])
    sim.step(torch.zeros(1, 1, 2, device=device))
    assert sim.target_pos[0, 0, 0].item() == pytest.approx(0.97, abs=1e-5)
    assert abs(abs(sim.target_heading[0, 0].item()) - math.pi) < 1e-5  # heading mirrored about the normal


def test_robots_stop_at_the_wall(device):
    sim = world(device, n_targets=0, arena_radius=1.0)
    sim.set_state(robot_pos=[[[0.95, 0.0]]], robot_heading=[[0.0]])
    sim.step(torch.tensor([[[0.0, 1.0]]], device=device))
    torch.testing.assert_close(sim.robot_pos, torch.tensor([[[1.0, 0.0]]], device=device))


def test_static_targets_never_move(device):
    sim = world(device, n_envs=3, n_targets=4, static_targets=True)
    start = sim.target_pos.clone()
    for _ in range(10):
        sim.step(torch.rand(3, 1, 2).to(device))
    assert torch.equal(sim.target_pos, start)


def run(sim: CMOMMT, n_steps: int = 50) -> tuple[torch.Tensor, torch.Tensor]:
    sim.reset(seed=11)
    robots, targets = [], []
    for t in range(n_steps):
        # a deterministic action that depends on the environment's own state only
        actions = torch.stack((torch.sin(sim.robot_pos[..., 0] * 3 + t), torch.sigmoid(sim.robot_pos[..., 1])), dim=-1)
        sim.step(actions)
        robots.append(sim.robot_pos.clone())
        targets.append(sim.target_pos.clone())
    return torch.stack(robots), torch.stack(targets)


def test_same_seed_same_trajectories(device):
    a = run(CMOMMT(4, 3, 5, device=device))
    b = run(CMOMMT(4, 3, 5, device=device))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    sim = CMOMMT(4, 3, 5, device=device)
    first = sim.reset(seed=11), sim.target_pos.clone()
    assert not torch.equal(sim.reset(seed=12), first[0])  # another seed, another world
    assert not torch.equal(sim.reset() if sim.reset(seed=11) is not None else None, first[0])  # next episode


def test_environment_trajectory_does_not_depend_on_the_batch(device):
    alone_robots, alone_targets = run(CMOMMT(1, 3, 5, device=device))
    batch_robots, batch_targets = run(CMOMMT(1000, 3, 5, device=device))
    assert torch.equal(alone_robots[:, 0], batch_robots[:, 0])
    assert torch.equal(alone_targets[:, 0], batch_targets[:, 0])
    # a chunk of the batch (env_offset) reproduces the same environments of the whole
    chunk_robots, _ = run(CMOMMT(10, 3, 5, device=device, env_offset=500))
    assert torch.equal(chunk_robots, batch_robots[:, 500:510])
    # and environments differ from each other
    assert not torch.equal(batch_robots[:, 0], batch_robots[:, 1])


def test_counter_uniform_is_uniform_and_independent_of_shape():
    u = counter_uniform(0, 1, torch.arange(200_000))
    assert 0 <= u.min() and u.max() < 1
    assert abs(u.mean().item() - 0.5) < 0.005 and abs(u.var().item() - 1 / 12) < 0.002
    assert torch.equal(counter_uniform(0, 1, torch.arange(10)), u[:10])
    counts = torch.histc(u, bins=10, min=0, max=1)
    assert (counts - 20_000).abs().max() < 800


def test_reset_uniform_in_the_disk():
    sim = CMOMMT(2000, 1, 1, arena_radius=2.0)
    sim.reset()
    radius = torch.linalg.vector_norm(sim.target_pos, dim=-1).flatten()
    # uniform in the disk: P(r <= 1) = 1/4 of the area
    assert abs((radius <= 1.0).float().mean().item() - 0.25) < 0.04
    assert radius.max() <= 2.0


def test_performance_is_mean_observed_fraction():
    history = torch.tensor([[[True, False]], [[True, True]]])  # (T=2, E=1, M=2)
    assert performance(history).tolist() == [0.75]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(arena_radius=0.0), "arena_radius"),
        (dict(sensor_range=-1.0), "sensor_range"),
        (dict(robot_max_speed=-0.1), "robot_max_speed"),
        (dict(target_max_speed=0.5), "target_max_speed"),
        (dict(p_turn=1.5), "p_turn"),
        (dict(n_sectors=0), "n_sectors"),
        (dict(sensor_range=torch.ones(5)), "sensor_range"),
    ],
)
def test_bad_construction_is_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CMOMMT(2, 3, 4, **kwargs)


def test_bad_actions_are_refused(device):
    sim = world(device, n_envs=2, n_robots=3)
    with pytest.raises(ValueError, match=r"\(E, R, 2\) = \(2, 3, 2\)"):
        sim.step(torch.zeros(2, 2, 2, device=device))
    bad = torch.zeros(2, 3, 2, device=device)
    bad[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        sim.step(bad)
