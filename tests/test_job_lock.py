"""One runner per sweep job (issue 15): an OS file lock in each job directory, and done.json
listing only the outputs of the run that finished."""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
import sys
from pathlib import Path

from lazyq_torch.app import LOCK_NAME

SWEEP = ["experiment.n_runs=2", "experiment.n_steps=10", "sim.arena_radius=2,3"]
JOB_NAMES = [f"experiment.n_runs=2,experiment.n_steps=10,sim.arena_radius={r}" for r in (2, 3)]


def start_sweep(sweep: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "lazyq_torch", "-m", f"hydra.sweep.dir={sweep}", *SWEEP],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_two_identical_sweeps_into_one_directory_run_each_job_once(tmp_path):
    sweep = tmp_path / "sweep"
    runners = [start_sweep(sweep), start_sweep(sweep)]
    outputs = [runner.communicate(timeout=600) for runner in runners]
    for runner, (stdout, stderr) in zip(runners, outputs):
        assert runner.returncode == 0, stderr[-2000:]
    stdout = "".join(out for out, _ in outputs)
    for name in JOB_NAMES:
        job = sweep / name
        ran = stdout.count(f"outputs in {job} (")
        skipped = stdout.count(f"lazyq: {job} is complete (checksums match); skipping")
        assert (ran, skipped) == (1, 1), (name, stdout)
        done = json.loads((job / "done.json").read_text())
        events = sorted(p.relative_to(job).as_posix() for p in (job / "tensorboard").rglob("events.*"))
        assert events and sorted(f for f in done["files"] if f.startswith("tensorboard/")) == events
        assert LOCK_NAME not in done["files"]


def test_a_runner_waits_for_the_holder_of_a_job_lock(tmp_path):
    """The test holds one job's lock: the sweep says so in one line, waits, then runs the job."""
    sweep = tmp_path / "sweep"
    locked = sweep / JOB_NAMES[0]
    locked.mkdir(parents=True)
    handle = os.open(locked / LOCK_NAME, os.O_RDWR | os.O_CREAT)
    fcntl.flock(handle, fcntl.LOCK_EX)
    os.pwrite(handle, f"{os.getpid()}\n".encode(), 0)
    runner = start_sweep(sweep)
    try:
        line = runner.stdout.readline()
        while line and "waiting" not in line:
            line = runner.stdout.readline()
        assert line.strip() == (
            f"lazyq: {locked} is being run by another runner (process {os.getpid()} holds "
            f"{LOCK_NAME}); waiting for it to finish"
        )
        assert not (locked / "done.json").exists()
    finally:
        os.close(handle)  # releases the lock
    stdout, stderr = runner.communicate(timeout=600)
    assert runner.returncode == 0, stderr[-2000:]
    assert f"outputs in {locked} (" in stdout
    assert all((sweep / name / "done.json").exists() for name in JOB_NAMES)


def test_done_json_lists_only_the_outputs_of_the_run_that_finished(tmp_path):
    """Files an earlier, unfinished run left (and the run did not rewrite) are not listed."""
    sweep = tmp_path / "sweep"
    job = sweep / JOB_NAMES[0]
    job.mkdir(parents=True)
    (job / "memory_run7.safetensors").write_bytes(b"left by a killed run of another config")
    (job / "results.csv").write_text("a half-written,row\n")
    result = subprocess.run(
        [sys.executable, "-m", "lazyq_torch", "-m", f"hydra.sweep.dir={sweep}", *SWEEP],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    files = json.loads((job / "done.json").read_text())["files"]
    assert "memory_run7.safetensors" not in files
    assert "results.csv" in files and files["results.csv"]["bytes"] == (job / "results.csv").stat().st_size
    assert {"summary.csv", "compare.png"} <= set(files)
