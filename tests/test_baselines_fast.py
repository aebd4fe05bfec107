"""The compiled baselines (``policies/csrc/baselines.c``) against their torch formulas, bit for bit.

``CenterOfGravityPolicy.act`` and ``ACMOMMTPolicy.act`` run the kernel on CPU; ``act_torch`` is
the torch code they ran before, kept as the reference and the fallback (CUDA, no compiler,
``LAZYQ_KERNELS=0``). Compared here on random states (team sizes up to the cascade of torch's
sums, heterogeneous ranges, per-environment arenas), on the edge cases (nothing sensed, a target
exactly at the range and at the force thresholds, coincident robots and targets), through whole
rollouts (the wandering random policy's held actions included), split over threads, and on every
SIMD build of the library.
"""

from __future__ import annotations

import os

import pytest
import torch

from lazyq_torch import native
from lazyq_torch.policies import ACMOMMTPolicy, CenterOfGravityPolicy, RandomPolicy, baseline_kernels
from lazyq_torch.sim import CMOMMT


needs_kernels = pytest.mark.skipif(
    baseline_kernels.library() is None, reason=f"no compiled baselines: {native.failure()}"
)

POLICIES = {
    "center_of_gravity": CenterOfGravityPolicy,
    "center_of_gravity_full_speed": lambda: CenterOfGravityPolicy(approach="full_speed"),
    "acmommt": ACMOMMTPolicy,
    "acmommt_variant": lambda: ACMOMMTPolicy(
        target_repel_until=0.3,
        target_full_from=0.7,
        robot_full_until=0.5,
        robot_zero_at=1.3,
        robot_weight=0.7,
        shared_target_weight=0.25,
        wander_p_change=0.3,
    ),
}


def random_world(
    n_envs: int, n_robots: int, n_targets: int, radius: float, seed: int, device: str = "cpu"
) -> tuple[CMOMMT, torch.Tensor]:
    """A world with robots and targets placed at random (per-robot ranges 0.5-1.5, per-env arenas)."""
    generator = torch.Generator().manual_seed(seed)
    ranges = 0.5 + torch.rand(n_robots, generator=generator)
    arenas = radius * (0.5 + torch.rand(n_envs, generator=generator))
    sim = CMOMMT(n_envs, n_robots, n_targets, arena_radius=arenas, sensor_range=ranges, seed=seed, device=device)
    sim.reset()
    box = arenas.view(-1, 1, 1) * 0.7
    situations = sim.set_state(
        robot_pos=(torch.rand(n_envs, n_robots, 2, generator=generator) * 2 - 1) * box,
        robot_heading=(torch.rand(n_envs, n_robots, generator=generator) * 2 - 1) * 4.0,
        target_pos=(torch.rand(n_envs, n_targets, 2, generator=generator) * 2 - 1) * box,
    )
    return sim, situations


def both(make, situations: torch.Tensor, sim: CMOMMT) -> tuple[torch.Tensor, torch.Tensor]:
    """act (the kernel on CPU) and act_torch of two fresh policies on the same state."""
    return make().act(situations, sim), make().act_torch(situations, sim)


def assert_same_bits(got: torch.Tensor, expected: torch.Tensor) -> None:
    assert got.dtype == expected.dtype == torch.float32 and got.shape == expected.shape
    differing = (got.view(torch.int32) != expected.view(torch.int32)).any(-1).nonzero()
    assert differing.numel() == 0, (
        f"{len(differing)} robots differ, first {differing[0].tolist()}: "
        f"{got[tuple(differing[0])].tolist()} vs {expected[tuple(differing[0])].tolist()}"
    )


@needs_kernels
@pytest.mark.parametrize("policy", sorted(POLICIES))
@pytest.mark.parametrize(
    ("n_envs", "n_robots", "n_targets"), [(1, 1, 1), (7, 2, 15), (5, 5, 0), (3, 10, 15), (4, 33, 17), (2, 17, 40)]
)
@pytest.mark.parametrize("radius", [0.8, 3.0, 9.0])
def test_act_equals_the_torch_formulas_on_random_states(policy, n_envs, n_robots, n_targets, radius):
    sim, situations = random_world(n_envs, n_robots, n_targets, radius, seed=n_envs * 31 + n_robots + n_targets)
    assert_same_bits(*both(POLICIES[policy], situations, sim))


@needs_kernels
@pytest.mark.parametrize("policy", sorted(POLICIES))
@pytest.mark.parametrize(("n_robots", "n_targets", "radius"), [(70, 65, 1.5), (300, 40, 2.0), (1030, 15, 3.0)])
def test_large_teams_sum_in_torch_order(policy, n_robots, n_targets, radius):
    """More than 64 robots or targets: torch's sum is a cascade of 4 partial sums, then of chunks
    of 16 rows (256 rows above 1024 robots); dense teams put many nonzero terms in each."""
    sim, situations = random_world(1, n_robots, n_targets, radius, seed=n_robots)
    assert_same_bits(*both(POLICIES[policy], situations, sim))


def placed(robot_pos, target_pos, sensor_range=1.0, heading=0.3) -> tuple[CMOMMT, torch.Tensor]:
    """One environment with the robots and targets at exactly these positions."""
    robot_pos = torch.tensor(robot_pos)
    target_pos = torch.tensor(target_pos, dtype=torch.float32).reshape(-1, 2)
    sim = CMOMMT(1, robot_pos.shape[0], target_pos.shape[0], arena_radius=20.0, sensor_range=sensor_range, seed=1)
    sim.reset()
    situations = sim.set_state(
        robot_pos=robot_pos[None],
        target_pos=target_pos[None],
        robot_heading=torch.full((1, robot_pos.shape[0]), heading),
    )
    return sim, situations


EDGE_CASES = {
    "nothing sensed": ([[0.0, 0.0], [5.0, 5.0]], [[2.5, 0.0], [-3.0, 1.0]]),
    "target exactly at the range": ([[0.0, 0.0]], [[1.0, 0.0]]),
    "target just beyond the range": ([[0.0, 0.0]], [[1.0000001, 0.0]]),
    "target at the repulsion threshold": ([[0.0, 0.0]], [[0.4, 0.0]]),
    "target at the full-force threshold": ([[0.0, 0.0]], [[0.0, -0.64]]),
    "target on the robot": ([[0.3, 0.3], [3.0, 3.0]], [[0.3, 0.3]]),
    "coincident robots": ([[1.0, 1.0], [1.0, 1.0], [1.5, 1.0]], [[1.2, 1.1], [8.0, 8.0]]),
    "robot exactly at the range": ([[0.0, 0.0], [0.0, 1.0]], [[9.0, 9.0]]),
    "a nearer robot shares the target": ([[0.0, 0.0], [0.5, 0.0]], [[0.8, 0.0], [-0.5, 0.2]]),
    "symmetric forces cancel": ([[0.0, 0.0]], [[0.8, 0.0], [-0.8, 0.0]]),
    "no targets at all": ([[0.0, 0.0], [0.2, 0.0]], []),
    # the square of the offset underflows: the distance is 0, below the offset (and the range)
    "tiny range": ([[0.0, 0.0], [0.0, 2e-24]], [[2e-24, 0.0], [3e-24, 1e-24]], 1e-24),
}


@needs_kernels
@pytest.mark.parametrize("policy", sorted(POLICIES))
@pytest.mark.parametrize("case", sorted(EDGE_CASES))
@pytest.mark.parametrize("heading", [0.3, -3.1, 3.14159265])
def test_edge_cases(policy, case, heading):
    robots, targets, *sensor_range = EDGE_CASES[case]
    sim, situations = placed(robots, targets, *sensor_range, heading=heading)
    assert_same_bits(*both(POLICIES[policy], situations, sim))


@needs_kernels
def test_the_edge_cases_take_the_branches_they_name():
    """The placements mean what their names say (in the torch reference)."""
    sim, _ = placed(*EDGE_CASES["target exactly at the range"])
    assert bool(sim.target_offsets()[2].all())
    sim, _ = placed(*EDGE_CASES["target just beyond the range"])
    assert not bool(sim.target_offsets()[2].any())
    sim, _ = placed(*EDGE_CASES["tiny range"])
    offsets, distances, sensed = sim.target_offsets()
    assert bool(sensed.all()) and bool((offsets[..., 0].abs() > distances).any())
    sim, situations = placed(*EDGE_CASES["nothing sensed"])
    policy = CenterOfGravityPolicy()
    assert torch.equal(policy.act(situations, sim), policy.wander._held)  # every robot wanders
    sim, situations = placed(*EDGE_CASES["a nearer robot shares the target"])
    alone = ACMOMMTPolicy(shared_target_weight=1.0).act_torch(situations, sim)
    assert not torch.equal(ACMOMMTPolicy().act(situations, sim)[0, 0], alone[0, 0])


def rollout_pair(make, n_envs, n_robots, radius, n_steps, seed, wander=None):
    """Two identical worlds, one driven by act, one by act_torch: (actions_act, actions_torch, sims)."""
    sims = [CMOMMT(n_envs, n_robots, 15, arena_radius=radius, seed=seed) for _ in range(2)]
    policies = [make(), make()]
    if wander is not None:
        for policy in policies:
            policy.wander = wander()
    records = ([], [])
    for episode in range(2):  # the second: the wander policy restarts at t == 0
        states = [sim.reset() for sim in sims]
        for _ in range(n_steps):
            for k, (policy, sim) in enumerate(zip(policies, sims)):
                actions = policy.act(states[k], sim) if k == 0 else policy.act_torch(states[k], sim)
                records[k].append(actions)
                states[k] = sim.step(actions).situations
    return records, sims


@needs_kernels
@pytest.mark.parametrize("policy", sorted(POLICIES))
@pytest.mark.parametrize(("n_envs", "n_robots", "radius"), [(45, 12, None), (20, 4, 3.0), (6, 25, 1.5)])
def test_rollouts_are_identical(policy, n_envs, n_robots, radius):
    if radius is None:  # fig6_8's batching: 9 radii x 5 runs in the E dimension
        radius = torch.tensor([1.0, 2, 3, 4, 5, 6, 7, 8, 9]).repeat_interleave(5)
    (fast, reference), sims = rollout_pair(POLICIES[policy], n_envs, n_robots, radius, 40, seed=7)
    for t, (got, expected) in enumerate(zip(fast, reference)):
        assert torch.equal(got, expected), f"step {t}"
    assert torch.equal(sims[0].robot_pos, sims[1].robot_pos)
    assert torch.equal(sims[0].target_pos, sims[1].target_pos)


class SlowWander(RandomPolicy):
    """A wander policy the kernel does not copy: it acts in torch, the kernel takes its actions."""

    def act(self, situations, sim=None):
        return super().act(situations, sim) * 0.5


@needs_kernels
@pytest.mark.parametrize("policy", ["center_of_gravity", "acmommt"])
@pytest.mark.parametrize(
    "wander",
    [
        lambda: RandomPolicy(1.0, stream=1001),
        lambda: RandomPolicy(0.0, stream=1001),
        lambda: SlowWander(0.2, stream=1005),
    ],
    ids=["always", "never", "torch"],
)
def test_rollouts_with_other_wander_policies(policy, wander):
    (fast, reference), _ = rollout_pair(POLICIES[policy], 9, 6, 4.0, 30, seed=3, wander=wander)
    assert all(torch.equal(got, expected) for got, expected in zip(fast, reference))


@needs_kernels
@pytest.mark.parametrize("policy", sorted(POLICIES))
def test_split_over_threads_is_identical(policy, monkeypatch):
    monkeypatch.setattr(baseline_kernels, "_PARALLEL_WORK", 0)
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        sim, situations = random_world(13, 9, 15, 3.0, seed=2)
        assert_same_bits(*both(POLICIES[policy], situations, sim))
    finally:
        torch.set_num_threads(previous)


@needs_kernels
def test_changed_parameters_reach_the_kernel():
    sim, situations = random_world(6, 8, 15, 1.5, seed=9)
    policy = ACMOMMTPolicy()
    before = policy.act(situations, sim)
    policy.shared_target_weight, policy.robot_weight = 0.9, 0.2
    changed = ACMOMMTPolicy(shared_target_weight=0.9, robot_weight=0.2)
    assert_same_bits(policy.act(situations, sim), changed.act_torch(situations, sim))
    assert not torch.equal(before, changed.act_torch(situations, sim))


def test_center_of_gravity_at_full_speed_moves_at_full_speed_while_it_senses(device):
    sim, situations = random_world(6, 8, 5, 5.0, seed=9, device=device)
    target_pos = sim.target_pos.clone()
    target_pos[0] = sim.robot_pos[0, 0] + torch.tensor([0.03, 0.02], device=device)  # 0.036 from robot 0
    situations = sim.set_state(robot_pos=sim.robot_pos, robot_heading=sim.robot_heading, target_pos=target_pos)
    sensing = sim.target_offsets()[2].any(-1)
    assert sensing.any() and not sensing.all()
    full = CenterOfGravityPolicy(approach="full_speed").act(situations, sim)
    settle = CenterOfGravityPolicy().act(situations, sim)
    assert torch.equal(full[..., 1][sensing], torch.ones_like(full[..., 1][sensing]))
    assert float(settle[0, 0, 1]) == pytest.approx(0.36, abs=1e-3)  # the default settles on a near centroid
    assert torch.equal(full[..., 0], settle[..., 0])  # the same turn towards the centroid
    assert torch.equal(full[~sensing], settle[~sensing])  # the same wander
    with pytest.raises(ValueError, match=r"^approach must be one of \('centroid', 'full_speed'\), got 'fast'"):
        CenterOfGravityPolicy(approach="fast")


@needs_kernels
def test_the_kernel_decides_on_cpu(monkeypatch):
    sim, situations = random_world(3, 4, 5, 2.0, seed=0)
    calls = []
    real = baseline_kernels._call
    monkeypatch.setattr(baseline_kernels, "_call", lambda *args: calls.append(args[0].__name__) or real(*args))
    CenterOfGravityPolicy().act(situations, sim)
    ACMOMMTPolicy().act(situations, sim)
    assert calls == ["lq_center_of_gravity", "lq_acmommt"]


def test_without_kernels_act_is_the_torch_path(kernels_off, monkeypatch):
    monkeypatch.setattr(baseline_kernels, "_call", lambda *args: pytest.fail("the kernel ran with the kernels off"))
    sim, situations = random_world(4, 6, 15, 2.0, seed=4)
    for make in POLICIES.values():
        assert_same_bits(*both(make, situations, sim))


def test_act_on_every_device_equals_the_torch_formulas(device):
    """On CUDA act is the torch path on the device (the kernel is CPU only)."""
    sim, situations = random_world(5, 7, 15, 2.0, seed=6, device=device)
    for make in POLICIES.values():
        got, expected = both(make, situations, sim)
        assert got.device.type == device
        assert_same_bits(got, expected)


WORKLOAD = r"""
import hashlib, json, torch
torch.set_num_threads(1)
from lazyq_torch.policies import ACMOMMTPolicy, CenterOfGravityPolicy, baseline_kernels
from lazyq_torch.sim import CMOMMT
digest = hashlib.sha256()
for E, R, M, radius in ((6, 9, 15, 2.0), (1, 300, 40, 2.0), (20, 3, 15, 5.0)):
    for make in (CenterOfGravityPolicy, ACMOMMTPolicy):
        sim, policy = CMOMMT(E, R, M, arena_radius=radius, seed=R), make()
        situations = sim.reset()
        for _ in range(5):
            actions = policy.act(situations, sim)
            digest.update(actions.numpy().tobytes())
            situations = sim.step(actions).situations
print(json.dumps({"digest": digest.hexdigest(), "built": baseline_kernels.library() is not None}))
"""


@needs_kernels
@pytest.mark.skipif(os.uname().machine not in ("x86_64", "AMD64"), reason="x86-64 build settings")
def test_every_build_gives_the_same_actions(tmp_path, isolated_build):
    """The library's box tests use lazyq_simd.h's vectors: native, x86-64 (portable vectors) and
    forced scalar builds give the same actions, bit for bit."""
    import concurrent.futures

    def build_and_run(name: str, march: str, cflags: str) -> dict:
        result = isolated_build(WORKLOAD, march, cflags, tmp_path / name)
        assert result["built"] and list((tmp_path / name).glob("lazyq_baselines_*.so")), name
        return result

    builds = (("native", "native", ""), ("x86-64", "x86-64", ""), ("scalar", "x86-64", "-DLQ_FORCE_SCALAR"))
    with concurrent.futures.ThreadPoolExecutor(max_workers=len(builds)) as pool:  # side by side: on 2 cores, faster
        futures = {name: pool.submit(build_and_run, name, march, cflags) for name, march, cflags in builds}
        results = {name: future.result() for name, future in futures.items()}
    assert len({result["digest"] for result in results.values()}) == 1, results
