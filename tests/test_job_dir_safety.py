"""What the app writes into job and sweep directories that another user may share: never through
a link planted there, never outside the job directory (lazyq_torch/app/job_dir.py, lazyq_torch/files.py).

The attacker pre-creates a predictable job directory (``<sweep>/<overrides>``) holding links to
files of the victim's (``outside``); the run must leave every one of them as it was.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from lazyq_torch import files
from lazyq_torch.app import LOCK_NAME, UnsafeJobDirectory, _remove_old_tree, check_job_directory, job_lock
from lazyq_torch.experiments.common import write_csv

pytestmark = pytest.mark.skipif(os.name != "posix", reason="needs POSIX links")

SWEEP = ["experiment.n_runs=2", "experiment.n_steps=10", "tensorboard=false"]
OUTPUT_NAMES = [
    "results.csv",
    "summary.csv",
    "compare.png",
    "done.json",
    "failed.json",
    "results.csv.tmp",
    "summary.csv.tmp",
    "done.json.tmp",
]  # the last three: the old temporaries


def snapshot(root: Path) -> dict[str, tuple[int, int, bytes]]:
    """(size, mtime in ns, bytes) of every file under ``root``, and every directory (as None)."""
    return {
        p.relative_to(root).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes())
        if p.is_file()
        else None
        for p in sorted(root.rglob("*"))
    }


def victim_files(outside: Path, names: list[str]) -> None:
    outside.mkdir(parents=True, exist_ok=True)
    for name in names:
        (outside / name).write_text(f"the victim's {name}, not to be touched\n")


def run_sweep(sweep: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lazyq_torch", "-m", f"hydra.sweep.dir={sweep}", *SWEEP, *args],
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_a_planted_link_in_a_job_directory_touches_nothing_outside_it(tmp_path):
    """Job r=2: the lock is a link (refused in one line, its siblings run on); job r=3: a hard link
    as the lock (refused); job r=4: every output and old temporary name is a link, and
    tensorboard/ a link to a directory: it runs, and writes its own files."""
    sweep, outside = tmp_path / "sweep", tmp_path / "outside"
    victim_files(outside, ["lock", "hard_lock", *OUTPUT_NAMES])
    (outside / "events").mkdir()
    (outside / "events" / "keep").write_text("the victim's events")
    jobs = {
        r: sweep / f"experiment.n_runs=2,experiment.n_steps=10,sim.arena_radius={r},tensorboard=False"
        for r in (2, 3, 4)
    }
    for job in jobs.values():
        job.mkdir(parents=True)
    (jobs[2] / LOCK_NAME).symlink_to(outside / "lock")
    os.link(outside / "hard_lock", jobs[3] / LOCK_NAME)
    for name in OUTPUT_NAMES:
        (jobs[4] / name).symlink_to(outside / name)
    (jobs[4] / "tensorboard").symlink_to(outside / "events")
    before = snapshot(outside)
    result = run_sweep(sweep, "sim.arena_radius=2,3,4")
    assert result.returncode == 0, result.stderr[-3000:]
    assert snapshot(outside) == before
    refusals = [line for line in result.stderr.splitlines() if line.startswith("lazyq:")]
    assert refusals == [
        f"lazyq: {jobs[2] / LOCK_NAME} is a symbolic link: not running the job",
        (
            f"lazyq: {jobs[3] / LOCK_NAME} is not a regular file of one name (a hard link to another "
            f"file?): not running the job"
        ),
    ], result.stderr[-3000:]
    assert not (jobs[2] / "results.csv").exists() and not (jobs[3] / "results.csv").exists()
    for name in ["results.csv", "summary.csv", "compare.png", "done.json"]:
        assert (jobs[4] / name).is_file() and not (jobs[4] / name).is_symlink(), name
    assert not (jobs[4] / "tensorboard").is_symlink()


def test_override_values_with_slashes_or_dots_name_one_job_directory_inside_the_sweep(tmp_path):
    """A job's directory is its overrides with '/' and '%' percent-encoded: a value with '..' stays
    inside the sweep directory (nothing, not even Hydra's .hydra/, is written where it pointed),
    and values that are paths of one another (v, v/w) are sibling jobs, not nested ones."""
    sweep = tmp_path / "a" / "b" / "sweep"
    victim = tmp_path / "a" / "victim"  # where <sweep>/experiment.name=../../../../victim would lead
    victim_files(victim, ["done.json", "failed.json"])
    before = snapshot(tmp_path / "a")
    result = run_sweep(sweep, "experiment.name=../../../../victim,v,v/w%")
    assert result.returncode == 0, result.stderr[-3000:]
    assert snapshot(victim) == {k[len("victim/") :]: v for k, v in before.items() if k.startswith("victim/")}
    assert sorted(p.name for p in victim.iterdir()) == ["done.json", "failed.json"]
    prefix = "experiment.n_runs=2,experiment.n_steps=10,experiment.name="
    assert {p.name for p in sweep.iterdir() if p.is_dir()} == {
        f"{prefix}..%2F..%2F..%2F..%2Fvictim,tensorboard=False",
        f"{prefix}v,tensorboard=False",
        f"{prefix}v%2Fw%25,tensorboard=False",
    }
    assert all((job / "done.json").is_file() for job in sweep.iterdir() if job.is_dir())


def test_a_job_directory_outside_its_sweep_directory_is_refused_and_nothing_deleted(tmp_path):
    """With Hydra's own layout (``hydra.sweep.subdir=${hydra.job.override_dirname}``, values as
    given) a value with '..' leads out of the sweep directory: refused in one line, exit 2."""
    sweep = tmp_path / "a" / "b" / "sweep"
    victim = tmp_path / "a" / "victim"  # where <sweep>/experiment.name=../../../../victim leads
    victim_files(victim, ["done.json", "failed.json"])
    (victim / "tensorboard").mkdir()
    (victim / "tensorboard" / "events.out").write_text("the victim's events")
    before = snapshot(victim)
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "lazyq_torch",
            "-m",
            f"hydra.sweep.dir={sweep}",
            "hydra.sweep.subdir=${hydra.job.override_dirname}",
            "experiment.name=../../../../victim",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 2, result.stderr[-3000:]
    assert [line for line in result.stderr.splitlines() if line.strip()] == [
        (
            f"lazyq: job directory {victim} is not inside its sweep directory {sweep} (an override value with '..', "
            f"or a link?): not running it"
        )
    ]
    after = snapshot(victim)
    assert {k: v for k, v in after.items() if not k.startswith(".hydra") and k != "lazyq.log"} == before


def test_check_job_directory(tmp_path):
    sweep = tmp_path / "multirun" / "compare"
    (sweep / "a=1").mkdir(parents=True)
    check_job_directory(sweep / "a=1", sweep)
    check_job_directory(sweep / "memory.path=" / "data" / "m.bin", sweep)  # a value with slashes: inside
    check_job_directory(sweep, sweep)  # a multirun without overrides (`lazyq -m hydra/launcher=local`)
    for job in [
        Path(os.path.abspath(sweep / "+zz=../../../../victim")),
        sweep / "+zz=.." / ".." / "..",
        sweep.parent / "compare2",
        tmp_path / "elsewhere",
    ]:
        with pytest.raises(UnsafeJobDirectory, match="is not inside its sweep directory"):
            check_job_directory(job, sweep)
    (tmp_path / "elsewhere").mkdir()
    (sweep / "b=1").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(UnsafeJobDirectory, match="is not inside its sweep directory"):
        check_job_directory(sweep / "b=1", sweep)
    (sweep / "d=").symlink_to(tmp_path / "elsewhere")  # a value with a slash, through another user's link
    with pytest.raises(UnsafeJobDirectory, match="is not inside its sweep directory"):
        check_job_directory(sweep / "d=" / "x", sweep)
    (sweep / "c=1").symlink_to(sweep / "a=1")  # a link to a sibling: two jobs would share one directory
    with pytest.raises(UnsafeJobDirectory, match="is a symbolic link"):
        check_job_directory(sweep / "c=1", sweep)


@pytest.mark.parametrize("kind", ["symbolic link", "hard link", "dangling link"])
def test_the_job_lock_never_writes_through_a_link(tmp_path, kind):
    job, outside = tmp_path / "job", tmp_path / "outside"
    job.mkdir()
    victim_files(outside, ["target"])
    if kind == "hard link":
        os.link(outside / "target", job / LOCK_NAME)
    else:
        (job / LOCK_NAME).symlink_to(outside / ("target" if kind == "symbolic link" else "new"))
    before = snapshot(outside)
    with pytest.raises(UnsafeJobDirectory, match="not running the job"), job_lock(job):
        pass
    assert snapshot(outside) == before


def test_the_job_lock_of_a_fresh_directory_holds_the_pid(tmp_path):
    with job_lock(tmp_path / "job"):
        assert (tmp_path / "job" / LOCK_NAME).read_text() == f"{os.getpid()}\n"


def test_outputs_replace_a_planted_link_and_never_write_through_it(tmp_path):
    job, outside = tmp_path / "job", tmp_path / "outside"
    job.mkdir()
    victim_files(outside, ["results.csv", "results.csv.tmp", "stale"])
    (job / "results.csv").symlink_to(outside / "results.csv")
    (job / "results.csv.tmp").symlink_to(outside / "results.csv.tmp")
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = job / f".results.csv{files.TMP_MARK}{dead.pid}-0000"  # a killed writer's temporary file
    stale.write_text("half")
    planted = job / f".results.csv{files.TMP_MARK}{dead.pid}-1111"  # a link of that form: not followed
    planted.symlink_to(outside / "stale")
    before = snapshot(outside)
    write_csv(job / "results.csv", [{"a": 1, "b": 2}])
    assert snapshot(outside) == before
    assert not (job / "results.csv").is_symlink() and (job / "results.csv").read_text() == "a,b\n1,2\n"
    assert not stale.exists() and planted.is_symlink()


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "done.json"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="boom"), files.open_atomic(target) as handle:
        handle.write("half")
        raise RuntimeError("boom")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["done.json"]


def test_old_outputs_are_removed_without_leaving_the_job_directory(tmp_path):
    job, outside = tmp_path / "job", tmp_path / "outside"
    job.mkdir()
    victim_files(outside, ["events"])
    (job / "tensorboard").symlink_to(outside)
    _remove_old_tree(job / "tensorboard")
    assert not os.path.lexists(job / "tensorboard") and (outside / "events").exists()
    (job / "tensorboard").mkdir()
    (job / "tensorboard" / "inner").symlink_to(outside)
    (job / "tensorboard" / "old.events").write_text("")
    _remove_old_tree(job / "tensorboard")
    assert not os.path.lexists(job / "tensorboard") and (outside / "events").exists()
