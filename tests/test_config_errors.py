"""Every bad value, one line: sizes that cannot fit, memory files and their use, seeds,
devices, CUDA tensors without CUDA, K / k larger than the memory, a huge k."""

from __future__ import annotations

import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from lazyq_torch.app import CONFIG_DIR
from lazyq_torch.config import ConfigError, validate
from lazyq_torch.memory import explore
from lazyq_torch.policies import LazyQPolicy, RandomPolicy
from lazyq_torch.sim import CMOMMT


def composed(*overrides: str):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def refused(*overrides: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        validate(composed(*overrides))


def lazyq(tmp_path: Path, *overrides: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lazyq_torch", f"hydra.run.dir={tmp_path / 'run'}", *overrides],
        capture_output=True,
        text=True,
        timeout=600,
    )


def assert_one_line_config_error(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode == 2, result.stderr[-3000:]
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("lazyq: config error: "), result.stderr[-3000:]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.fixture(scope="module")
def memory_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("memory") / "memory.safetensors"
    explore(CMOMMT(1, 1, 15, arena_radius=1.5, static_targets=True, seed=1), RandomPolicy(0.05), 40).save(path)
    return path


# ------------------------------------------------------------------------------ sizes that cannot fit
@pytest.mark.parametrize(
    "override, key",
    [
        ("sim.n_robots=1e9", "sim.n_robots"),
        ("sim.n_targets=1000000000", "sim.n_targets"),
        ("experiment.n_runs=1000000000000", "experiment.n_runs"),
        ("memory.n_steps=100000000000", "memory.n_steps"),
    ],
)
def test_sizes_that_cannot_fit_are_refused_with_the_estimated_bytes(override, key):
    refused(
        override,
        match=re.escape(f"{key}=") + r".*must be small enough to fit in memory: .*need about "
        r"[0-9.e+]+ bytes, more than the [0-9.e+]+ bytes available",
    )


def test_the_default_sizes_fit():
    validate(composed("sim.n_robots=30", "sim.n_targets=100", "experiment.n_runs=1000"))


def test_a_world_too_large_is_one_line_and_exit_2(tmp_path):
    result = lazyq(tmp_path, "sim.n_robots=1e9")
    assert_one_line_config_error(result, "sim.n_robots=1000000000 is not allowed", "bytes")


# ------------------------------------------------------------------------------ seeds
@pytest.mark.parametrize("seed", [2**32, 2**40, -1])
def test_seeds_outside_32_bits_are_refused(seed):
    refused(f"seed={seed}", match=re.escape(f"seed={seed} is not allowed: must be an integer in [0, 4294967296)"))


def test_the_largest_seed_is_accepted():
    validate(composed(f"seed={2**32 - 1}"))


# ------------------------------------------------------------------------------ devices
@pytest.mark.parametrize("device", ["banana", "cuda:banana", "meta"])
def test_devices_that_are_not_devices_are_refused(device):
    refused(f"device={device}", match=re.escape(f"device='{device}' is not allowed"))


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_without_cuda_is_refused_at_validation(tmp_path):
    refused("device=cuda", match=re.escape("device='cuda' is not allowed: must be cpu on this machine"))
    assert_one_line_config_error(lazyq(tmp_path, "device=cuda"), "device='cuda' is not allowed")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_a_cuda_index_beyond_the_gpus_is_refused():
    refused(f"device=cuda:{torch.cuda.device_count()}", match="is not allowed: must be cpu or cuda:0")


# ------------------------------------------------------------------------------ every option's range, by its owner
EVERY_RANGE = [
    (("seed=-1",), "seed"),
    (("n_threads=0",), "n_threads"),
    (("sim.n_envs=0",), "sim.n_envs"),
    (("sim.n_robots=0",), "sim.n_robots"),
    (("sim.n_targets=-1",), "sim.n_targets"),
    (("sim.n_sectors=0",), "sim.n_sectors"),
    (("sim.arena_radius=0",), "sim.arena_radius"),
    (("sim.sensor_range=-1",), "sim.sensor_range"),
    (("sim.robot_max_speed=-1",), "sim.robot_max_speed"),
    (("sim.target_max_speed=-1",), "sim.target_max_speed"),
    (("sim.p_turn=2",), "sim.p_turn"),
    (("policy.p_change=-0.1",), "policy.p_change"),
    (("policy=center_of_gravity", "policy.wander_p_change=2"), "policy.wander_p_change"),
    (("sim.static_targets=3",), "sim.static_targets"),
    (("sim.allow_fast_targets=3",), "sim.allow_fast_targets"),
    (("tensorboard=3",), "tensorboard"),
    (("derive_seed=3",), "derive_seed"),
    (("progress=sometimes",), "progress"),
    (("experiment.n_steps=0",), "experiment.n_steps"),
    (("experiment.n_runs=0",), "experiment.n_runs"),
    (("experiment=fig9", "experiment.n_runs_lazy=0"), "experiment.n_runs_lazy"),
    (("policy=lazy_q", "policy.n_candidates=0"), "policy.n_candidates"),
    (("policy=lazy_q", "policy.set_size=0"), "policy.set_size"),
    (("policy=lazy_q", "policy.action_weight=-1"), "policy.action_weight"),
    (("policy=lazy_q", "policy.situation_dim=0"), "policy.situation_dim"),
    (("matcher=faiss_ivf", "matcher.nlist=0"), "matcher.nlist"),
    (("matcher=kernel_ivf", "matcher.nprobe=0"), "matcher.nprobe"),
    (("aggregator.reduction=median",), "aggregator.reduction"),
    (("experiment=fig9", "experiment.memory_sizes=[0]"), "experiment.memory_sizes[0]"),
    (("experiment=fig3", "experiment.set_sizes=[0]"), "experiment.set_sizes[0]"),
    (("experiment=fig3", "experiment.memory_size=0"), "experiment.memory_size"),
    (("experiment=fig6_8", "experiment.robots=[0]"), "experiment.robots[0]"),
    (("experiment=fig6_8", "experiment.radii=[0]"), "experiment.radii[0]"),
    (("memory.n_targets_min=-1",), "memory.n_targets_min"),
    (("memory.n_targets_max=-1",), "memory.n_targets_max"),
    (("memory.n_targets_min=30",), "memory.n_targets_min"),
    (("memory.n_steps=0",), "memory.n_steps"),
    (("memory.sim.arena_radius=0",), "memory.sim.arena_radius"),
    (("memory.policy.p_change=2",), "memory.policy.p_change"),
    (("policy=acmommt", "policy.target_repel_until=0"), "policy.target_repel_until"),
    (("policy=acmommt", "policy.target_full_from=1.5"), "policy.target_full_from"),
    (("policy=acmommt", "policy.target_repel_until=0.7"), "policy.target_repel_until"),
    (("policy=acmommt", "policy.robot_full_until=-1"), "policy.robot_full_until"),
    (("policy=acmommt", "policy.robot_zero_at=0.5"), "policy.robot_zero_at"),
    (("policy=acmommt", "policy.robot_weight=-1"), "policy.robot_weight"),
    (("policy=acmommt", "policy.shared_target_weight=2"), "policy.shared_target_weight"),
    (("experiment.policies.acmommt.wander_p_change=-1",), "experiment.policies.acmommt.wander_p_change"),
    (("policy=lazy_count", "policy.utility=reward"), "policy.utility"),
    (("policy=lazy_dyna", "policy.discount=1.0"), "policy.discount"),
    (("policy=lazy_dyna", "policy.n_sweeps=-1"), "policy.n_sweeps"),
    (("policy=lazy_grid", "policy.candidates=all"), "policy.candidates"),
    (("policy=lazy_tiebreak", "policy.order=max"), "policy.order"),
    (("policy=lazy_advantage", "policy.baseline=state"), "policy.baseline"),
    (("policy=lazy_advantage", "policy.baseline_size=0"), "policy.baseline_size"),
    (("policy=lazy_coherence", "policy.set_size_rule=auto"), "policy.set_size_rule"),
    (("policy=lazy_smooth", "policy.ring_smoothing=-1"), "policy.ring_smoothing"),
    (("policy=lazy_learned", "policy.situation_transform.hidden_dim=0"), "policy.situation_transform.hidden_dim"),
    (("policy=lazy_learned", "policy.situation_transform.batch_size=0"), "policy.situation_transform.batch_size"),
    (
        ("policy=lazy_learned", "policy.situation_transform.max_train_entries=1"),
        "policy.situation_transform.max_train_entries",
    ),
    (("policy=lazy_learned", "policy.situation_transform.weight_decay=-1"), "policy.situation_transform.weight_decay"),
    (("experiment=beyond", "experiment.fig9.n_runs_baselines=0"), "experiment.fig9.n_runs_baselines"),
    (("experiment=beyond", "experiment.fig9.memory_size=0"), "experiment.fig9.memory_size"),
    (("experiment=beyond", "experiment.variants.lazy_dyna.discount=2"), "experiment.variants.lazy_dyna.discount"),
    (("experiment=fig11", "experiment.policies.collective.set_size=0"), "experiment.policies.collective.set_size"),
    (("experiment=fig11", "experiment.memories.collective.n_steps=0"), "experiment.memories.collective.n_steps"),
]
"""One bad value of every option with a range, and the full key its refusal must start with."""


@pytest.mark.parametrize("overrides, key", EVERY_RANGE, ids=[" ".join(o) for o, _ in EVERY_RANGE])
def test_every_range_is_refused_by_its_owner_naming_the_full_key(overrides, key):
    with pytest.raises(ConfigError, match="^" + re.escape(key + "=") + ".* is not allowed: "):
        validate(composed(*overrides))


# ------------------------------------------------------------------------------ memory.path
def one_line_config_error(*overrides: str) -> str:
    """The app's config check in this process: the message of its ConfigError, one line (the
    app prints it after ``lazyq: config error: `` and exits with 2: the subprocess tests here)."""
    with pytest.raises(ConfigError) as caught:
        validate(composed(*overrides))
    message = str(caught.value)
    assert message and "\n" not in message, message
    return message


def test_a_missing_memory_file_is_one_line_and_exit_2(tmp_path):
    missing = tmp_path / "nonexistent.safetensors"
    message = one_line_config_error("policy=lazy_q", f"memory.path={missing}")
    assert message.startswith(f"memory.path='{missing}' is not allowed: must be a lazy memory file"), message
    assert "no such file" in message, message


def test_a_file_that_is_not_a_memory_is_one_line_and_exit_2(tmp_path):
    message = one_line_config_error("policy=lazy_q", "memory.path=/etc/passwd")
    assert message.startswith("memory.path='/etc/passwd' is not allowed"), message
    assert "corrupt header" in message, message


def test_a_memory_file_with_bad_tensor_bytes_is_one_line_and_exit_2(tmp_path, memory_file):
    """Only the full load sees a tensor checksum: still the same one-line config error."""
    damaged = tmp_path / "damaged.safetensors"
    data = bytearray(memory_file.read_bytes())
    data[-1] ^= 0x01
    damaged.write_bytes(bytes(data))
    validate(composed("policy=lazy_q", f"memory.path={damaged}"))  # the header is fine
    result = lazyq(tmp_path, "policy=lazy_q", f"memory.path={damaged}", "experiment.n_runs=2", "experiment.n_steps=5")
    assert_one_line_config_error(result, "checksum mismatch for tensor utilities", str(damaged))


def test_a_directory_fifo_or_device_as_memory_path_is_refused(tmp_path):
    fifo = tmp_path / "pipe"
    import os

    os.mkfifo(fifo)
    for path, kind in ((tmp_path, "a directory"), (fifo, "a FIFO"), ("/dev/zero", "a character device")):
        refused("policy=lazy_q", f"memory.path={path}", match=re.escape(f"cannot read {kind}"))


@pytest.mark.parametrize("policy", ["random", "center_of_gravity", "acmommt"])
def test_memory_path_with_a_policy_that_uses_no_memory_is_refused(memory_file, policy):
    refused(
        f"policy={policy}",
        f"memory.path={memory_file}",
        match=r"memory\.path=.* is not allowed: must be null: no policy of this job uses a memory",
    )


def test_memory_path_with_fig11_names_where_its_memories_come_from(memory_file):
    refused("experiment=fig11", f"memory.path={memory_file}", match=r"experiment\.memories\.<name>\.path")


@pytest.mark.parametrize(
    "overrides",
    [
        ["policy=lazy_q"],
        ["experiment=fig9", "experiment.memory_sizes=[10,40]"],
        ["experiment=fig3", "experiment.memory_size=40"],
        ["experiment=fig2", "policy=lazy_dyna"],
    ],
)
def test_memory_path_with_a_job_that_uses_the_memory_is_accepted(memory_file, overrides):
    validate(composed(*overrides, f"memory.path={memory_file}"))


def test_a_memory_path_inside_an_experiments_memories_is_checked(tmp_path):
    refused(
        "experiment=fig11",
        f"experiment.memories.cooperative.path={tmp_path / 'absent.safetensors'}",
        match=r"experiment\.memories\.cooperative\.path=.*no such file",
    )


# ------------------------------------------------------------------------------ K and k beyond the memory
def test_n_candidates_and_set_size_beyond_the_memory_are_clamped_with_a_warning_and_decide_the_same():
    memory = explore(CMOMMT(1, 3, 10, arena_radius=2, seed=1), RandomPolicy(0.05), 10)  # N = 30
    situations = CMOMMT(2, 3, 10, seed=2).reset()
    reference = LazyQPolicy(memory, n_candidates=30, set_size=30, seed=3)
    with pytest.warns(UserWarning) as caught:
        clamped = LazyQPolicy(memory, n_candidates=100_000, set_size=10**9, seed=3)
    messages = [str(w.message) for w in caught]
    assert any(
        "n_candidates=100000 is larger than the memory (N=30 entries): using n_candidates=30" in m for m in messages
    )
    assert any("set_size=1000000000 is larger than the memory (N=30 entries): using set_size=30" in m for m in messages)
    assert (clamped.n_candidates, clamped.set_size) == (30, 30)
    assert torch.equal(clamped.act(situations), reference.act(situations))


def test_a_policy_within_the_memory_gives_no_warning():
    memory = explore(CMOMMT(1, 3, 10, arena_radius=2, seed=1), RandomPolicy(0.05), 10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        LazyQPolicy(memory, n_candidates=30, set_size=30)


def test_the_issues_huge_n_candidates_runs_through_the_app(tmp_path, memory_file):
    """policy=lazy_q policy.n_candidates=100000 with a 40-entry memory: a warning, then the job runs."""
    result = lazyq(
        tmp_path,
        "policy=lazy_q",
        "policy.n_candidates=100000",
        f"memory.path={memory_file}",
        "experiment.n_runs=2",
        "experiment.n_steps=5",
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "n_candidates=100000 is larger than the memory (N=40 entries)" in result.stderr
    assert (tmp_path / "run" / "results.csv").exists()


def test_k_of_a_billion_is_a_clear_value_error():
    from lazyq_torch.matchers import CdistMatcher

    matcher = CdistMatcher()
    matcher.add(torch.rand(10, 3))
    with pytest.raises(
        ValueError,
        match=r"k=1000000000000 is too large: search\(k=1000000000000\) of B=4 queries "
        r"among 10 keys would need about [0-9.e+]+ bytes",
    ):
        matcher.search(torch.rand(4, 3), 10**12)


# ------------------------------------------------------------------------------ a CUDA tensor without CUDA
@pytest.fixture
def fake_cuda():
    """Tensors whose device is cuda:0 on a machine without CUDA (torch's fake tensors carry a device only)."""
    if torch.cuda.is_available():
        pytest.skip("needs a machine without CUDA")
    from torch._subclasses.fake_tensor import FakeTensorMode

    mode = FakeTensorMode(allow_non_fake_inputs=True)

    def make(*shape):
        with mode:
            return torch.zeros(*shape, device="cuda")

    return make


def test_a_cuda_tensor_to_a_matcher_names_the_device(fake_cuda):
    from lazyq_torch.matchers import CdistMatcher

    matcher = CdistMatcher()
    with pytest.raises(ValueError, match=r"keys is on device cuda:0, but this build of torch has no CUDA support"):
        matcher.add(fake_cuda(5, 3))
    matcher.add(torch.rand(5, 3))
    with pytest.raises(ValueError, match=r"queries is on device cuda:0"):
        matcher.search(fake_cuda(2, 3), 1)


def test_a_cuda_tensor_to_step_names_the_device(fake_cuda):
    sim = CMOMMT(2, 3, 4, seed=0)
    sim.reset()
    with pytest.raises(ValueError, match=r"actions is on device cuda:0"):
        sim.step(fake_cuda(2, 3, 2))


@pytest.mark.parametrize("make_policy", ["random", "center_of_gravity", "acmommt", "lazy_q"])
def test_a_cuda_tensor_to_act_names_the_device(fake_cuda, make_policy):
    from lazyq_torch.policies import ACMOMMTPolicy, CenterOfGravityPolicy

    sim = CMOMMT(2, 3, 4, seed=0)
    situations = sim.reset()
    memory = explore(CMOMMT(1, 3, 4, seed=1), RandomPolicy(), 5)
    policy = {
        "random": RandomPolicy,
        "center_of_gravity": CenterOfGravityPolicy,
        "acmommt": ACMOMMTPolicy,
        "lazy_q": lambda: LazyQPolicy(memory),
    }[make_policy]()
    policy.act(situations, sim)  # fine on the CPU
    with pytest.raises(ValueError, match=r"situations is on device cuda:0"):
        policy.act(fake_cuda(*situations.shape), sim)
