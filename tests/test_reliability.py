"""Reliability: resumable sweeps, failing jobs, derived seeds, bit-identical reruns, bounded state."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lazyq_torch.sim import CMOMMT


def lazyq(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lazyq_torch", *args], capture_output=True, text=True, timeout=600, cwd=cwd
    )


TINY = ["experiment.n_runs=2", "experiment.n_steps=10"]


def job_dirs(sweep: Path) -> dict[str, Path]:
    return {p.name: p for p in sweep.iterdir() if p.is_dir()}


def test_sweep_resumes_skips_complete_jobs_and_redoes_broken_ones(tmp_path):
    sweep = tmp_path / "sweep"
    first = lazyq("-m", f"hydra.sweep.dir={sweep}", *TINY, "sim.arena_radius=2,3")
    assert first.returncode == 0, first.stderr[-2000:]
    jobs = job_dirs(sweep)
    assert len(jobs) == 2 and all((j / "done.json").exists() for j in jobs.values())
    done = {name: json.loads((j / "done.json").read_text()) for name, j in jobs.items()}
    seeds = {d["seed"] for d in done.values()}
    assert len(seeds) == 2  # derived from each job's parameters
    # break one job's result (a truncated CSV, as a crash mid-write would leave)
    broken_name = sorted(jobs)[0]
    results = jobs[broken_name] / "results.csv"
    original = results.read_bytes()
    results.write_bytes(original[: len(original) // 2])

    second = lazyq("-m", f"hydra.sweep.dir={sweep}", *TINY, "sim.arena_radius=2,3")
    assert second.returncode == 0, second.stderr[-2000:]
    assert second.stdout.count("skipping") == 1
    assert f"{broken_name} is complete" not in second.stdout
    assert results.read_bytes() == original  # redone with the same derived seed: same result
    again = {name: json.loads((j / "done.json").read_text())["seed"] for name, j in jobs.items()}
    assert again == {name: d["seed"] for name, d in done.items()}


def test_a_failing_job_records_why_and_its_siblings_run(tmp_path):
    sweep = tmp_path / "sweep"
    result = lazyq("-m", f"hydra.sweep.dir={sweep}", *TINY, "sim.arena_radius=-1,2")
    assert result.returncode == 1  # the siblings ran; the multirun reports its failed job
    jobs = job_dirs(sweep)
    failed = [j for j in jobs.values() if (j / "failed.json").exists()]
    ok = [j for j in jobs.values() if (j / "done.json").exists()]
    assert len(failed) == 1 and len(ok) == 1
    reason = json.loads((failed[0] / "failed.json").read_text())["error"]
    assert "sim.arena_radius=-1" in reason and "must be" in reason
    assert f"lazyq: failed: {failed[0]}: " in result.stderr


@pytest.mark.slow  # default run: test_config_one_line.py::test_hydras_own_errors_are_one_line, policy=nope
def test_unknown_group_option_fails_clearly(tmp_path):
    result = lazyq(f"hydra.run.dir={tmp_path}", "policy=telepathy")
    assert result.returncode != 0
    assert "telepathy" in result.stderr and "Traceback" not in result.stderr


SAME_SEED = [
    ("compare", TINY),
    ("fig2", ["experiment.n_steps=15"]),
    ("fig3", ["experiment.memory_size=300", "experiment.set_sizes=[1,2,3]"]),
    ("fig6_8", ["experiment.robots=[2]", "experiment.radii=[2,3]", "experiment.n_runs=2", "experiment.n_steps=10"]),
    (
        "fig9",
        [
            "experiment.memory_sizes=[40]",
            "experiment.n_runs=2",
            "experiment.n_runs_lazy=1",
            "experiment.n_steps=15",
        ],
    ),
    ("fig11", ["experiment.robots=[3]", "experiment.radii=[2]", "experiment.n_runs=2", "experiment.n_steps=10"]),
]
"""Each experiment on a tiny setting."""


@pytest.mark.parametrize(
    "experiment, overrides",
    # two processes of the default experiment; every experiment twice in one process below, and in
    # two processes with -m slow
    [pytest.param(*case, marks=[] if case[0] == "compare" else [pytest.mark.slow]) for case in SAME_SEED],
)
def test_same_seed_gives_bit_identical_results(tmp_path, experiment, overrides):
    outputs = []
    for name in ("a", "b"):
        result = lazyq(f"experiment={experiment}", f"hydra.run.dir={tmp_path / name}", *overrides)
        assert result.returncode == 0, result.stderr[-2000:]
        outputs.append((tmp_path / name / "results.csv").read_bytes())
    assert outputs[0] == outputs[1]


@pytest.mark.parametrize(
    "experiment, overrides",
    # the default experiment's two processes above cover it in the default run
    [pytest.param(*case, marks=[pytest.mark.slow] if case[0] == "compare" else []) for case in SAME_SEED],
)
def test_same_seed_gives_bit_identical_results_in_one_process(tmp_path, experiment, overrides):
    """The app's job (:func:`~lazyq_torch.app.run_job`) twice in this process: nothing the first
    run leaves behind (generators, caches, thread pools) changes the second's results."""
    from hydra import compose, initialize_config_dir

    from lazyq_torch.app import CONFIG_DIR, run_job

    outputs = []
    for name in ("a", "b"):
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
            cfg = compose(config_name="config", overrides=[f"experiment={experiment}", "progress=false", *overrides])
        run_job(cfg, tmp_path / name)
        outputs.append((tmp_path / name / "results.csv").read_bytes())
    assert outputs[0] == outputs[1]


@settings(max_examples=25, deadline=None)
@given(
    actions=st.lists(st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)), min_size=6, max_size=6),
    radius=st.floats(0.2, 8.0),
    speed=st.floats(0.0, 2.0),
)
def test_arbitrary_actions_keep_everything_inside_and_bounded(actions, radius, speed):
    """Out-of-range actions are clipped: rotation to [-pi, pi], forward to [0, max speed]."""
    speed = float(torch.tensor(speed, dtype=torch.float32))  # the simulator keeps float32 speeds
    sim = CMOMMT(2, 3, 4, arena_radius=radius, robot_max_speed=speed, target_max_speed=speed * 0.5, p_turn=0.3, seed=1)
    sim.reset()
    tensor = torch.tensor(actions, dtype=torch.float32).view(2, 3, 2)
    for _ in range(5):
        before = sim.robot_pos.clone()
        result = sim.step(tensor)
        moved = torch.linalg.vector_norm(sim.robot_pos - before, dim=-1)
        assert (moved <= speed + 1e-4).all()
        assert (torch.linalg.vector_norm(sim.robot_pos, dim=-1) <= radius * (1 + 1e-5)).all()
        assert (torch.linalg.vector_norm(sim.target_pos, dim=-1) <= radius * (1 + 1e-5)).all()
        assert ((result.situations >= 0) & (result.situations <= 1)).all()
        assert torch.isfinite(sim.robot_heading).all() and (sim.robot_heading.abs() <= math.pi + 1e-6).all()


def _rss_mb() -> float:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


@pytest.mark.slow
def test_long_run_keeps_memory_flat(tmp_path):
    """Load: 100k steps of 1000 environments (10 robots, 15 targets), then 20k steps of a lazy-Q team.

    Both go through the app's loop (:func:`~lazyq_torch.experiments.runner.rollout`, one episode of
    1000 steps at a time, as ``experiment.n_steps`` does) and log every step to TensorBoard as the
    ``compare`` experiment does. The resident set is sampled after each episode; after two episodes
    of warm-up it must not grow (64 MB allowed for allocator noise): no growth from logging, the
    per-step records, the matchers' tie generators or the compiled kernels' buffers.
    """
    from torch.utils.tensorboard import SummaryWriter

    from lazyq_torch.experiments.runner import rollout
    from lazyq_torch.memory import explore
    from lazyq_torch.policies import LazyQPolicy, RandomPolicy

    writer = SummaryWriter(str(tmp_path / "tb"))

    def episodes(sim, policy, n_episodes, tag):
        samples = []
        for episode in range(n_episodes):
            result = rollout(sim, policy, 1000)
            for t, value in enumerate(result.observed_fraction.mean(1).tolist()):
                writer.add_scalar(f"{tag}/observed_fraction", value, episode * 1000 + t)
            samples.append(_rss_mb())
        print(f"{tag}: RSS MB after each 1000-step episode: {[round(s) for s in samples]}")
        assert max(samples[2:]) - samples[1] < 64, samples
        return samples

    episodes(CMOMMT(1000, 10, 15, seed=0), RandomPolicy(seed=0), 100, "random_E1000")
    memory = explore(CMOMMT(1, 10, 10, arena_radius=5.0, seed=1), RandomPolicy(seed=1), 90)
    episodes(CMOMMT(10, 10, 10, arena_radius=5.0, seed=2), LazyQPolicy(memory), 20, "lazy_q_E10")
    writer.close()
