"""Sweeps you can trust: several multiruns into one sweep directory, a failed job, a resumed job,
the job's log file, the policy names of a comparison, TensorBoard's HPARAMS across a policy sweep,
and the command line without torch.

Three real multiruns (the default experiment at 2 runs x 10 steps) share one sweep directory, as
the default ``multirun/<experiment>`` does:

1. ``lazyq -m policy=random,acmommt``: two jobs, Hydra job numbers 0 and 1;
2. ``lazyq -m seed=0,1``: numbers 0 and 1 again; the job ``seed=1`` fails (its ``results.csv``
   is a directory, so writing it fails);
3. after the cause is removed, ``lazyq -m seed=1``: the failed job alone, now number 0.
"""

from __future__ import annotations

import csv
import json
import logging
import logging.config
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import yaml

from lazyq_torch import collect
from lazyq_torch.app import CONFIG_DIR

COMMON = ["experiment.n_runs=2", "experiment.n_steps=10"]
POLICY_SWEEP = ["policy=random,acmommt", *COMMON]
SEED_SWEEP = ["seed=0,1", *COMMON, "tensorboard=false"]
FAILING = "experiment.n_runs=2,experiment.n_steps=10,seed=1,tensorboard=False"  # the failing job's directory


def lazyq(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lazyq_torch", *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=cwd,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory) -> dict:
    """The three multiruns of the module docstring; ``before_resume`` is a copy of the sweep
    directory after the first two."""
    root = tmp_path_factory.mktemp("multirun")
    sweep_dir = root / "multirun" / "compare"
    blocker = sweep_dir / FAILING / "results.csv"
    blocker.mkdir(parents=True)
    first = lazyq("-m", *POLICY_SWEEP, f"hydra.sweep.dir={sweep_dir}", cwd=root)
    assert first.returncode == 0, first.stdout[-2000:] + first.stderr[-3000:]
    second = lazyq("-m", *SEED_SWEEP, f"hydra.sweep.dir={sweep_dir}", cwd=root)
    before_resume = root / "before_resume"
    shutil.copytree(sweep_dir, before_resume)
    blocker.rmdir()
    resumed = lazyq("-m", "seed=1", *COMMON, "tensorboard=false", f"hydra.sweep.dir={sweep_dir}", cwd=root)
    assert resumed.returncode == 0, resumed.stdout[-2000:] + resumed.stderr[-3000:]
    return {"dir": sweep_dir, "before_resume": before_resume, "first": first, "second": second, "resumed": resumed}


def finished_jobs(sweep_dir: Path) -> dict[str, Path]:
    return {p.parent.relative_to(sweep_dir).as_posix(): p.parent for p in sweep_dir.rglob("done.json")}


def read(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def check_collects_exactly_the_rows_on_disk(sweep_dir: Path, n_jobs: int) -> collect.Collection:
    """Every finished job once, with exactly its results.csv rows, and every (job, policy) mean of
    the summary that of the job's own summary.csv."""
    jobs = finished_jobs(sweep_dir)
    assert len(jobs) == n_jobs
    collection = collect.collect(sweep_dir)
    assert sorted(job.key for job in collection.jobs) == sorted(jobs)
    rows: dict[str, list[dict]] = {}
    for row in collection.rows:
        rows.setdefault(row["job_dir"], []).append({k: row[k] for k in ("policy", "run", "performance")})
    assert rows == {key: read(path / "results.csv") for key, path in jobs.items()}
    table = {(entry["job_dir"], entry["policy"]): entry for entry in collect.summary(collection)}
    expected = {(key, row["policy"]): row for key, path in jobs.items() for row in read(path / "summary.csv")}
    assert set(table) == set(expected)
    for key, row in expected.items():
        assert table[key]["n"] == int(row["n"])
        assert table[key]["mean"] == pytest.approx(float(row["mean"]), rel=1e-12), key
    assert len(set(collection.labels.values())) == n_jobs  # no two jobs share a label in the table
    return collection


# ------------------------------------------------------------------------------ lazyq-collect
def test_two_multiruns_into_one_directory_and_a_failed_job_collect_the_rows_on_disk(sweeps):
    collection = check_collects_exactly_the_rows_on_disk(sweeps["before_resume"], n_jobs=3)
    assert [(job.key, reason) for job, reason in collection.skipped] == [(FAILING, collection.skipped[0][1])]
    assert collection.skipped[0][1].startswith("failed: IsADirectoryError")
    assert {collection.labels[k] for k in finished_jobs(sweeps["before_resume"])} == {
        "policy=random",
        "policy=acmommt",
        "seed=0 tensorboard=False",
    }


def test_a_resumed_job_collects_the_rows_on_disk(sweeps):
    check_collects_exactly_the_rows_on_disk(sweeps["dir"], n_jobs=4)


def test_collect_reports_the_failed_job_with_its_error(sweeps, tmp_path, capsys):
    assert collect.main([str(sweeps["before_resume"]), "--no-plot", "--out", str(tmp_path / "c.csv")]) == 0
    err = capsys.readouterr().err
    assert re.search(rf"skipped job .*{re.escape(FAILING)}: failed: IsADirectoryError", err), err


def test_collect_skips_a_job_whose_results_changed_since_it_finished(sweeps, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(sweeps["dir"], copy)
    changed = copy / FAILING / "results.csv"
    changed.write_text(changed.read_text() + "random,99,0.5\n")
    collection = collect.collect(copy)
    assert FAILING not in {job.key for job in collection.jobs}
    assert [(job.key, reason) for job, reason in collection.skipped] == [
        (FAILING, "results.csv differs from the one its done.json records")
    ]


# ------------------------------------------------------------------------------ exit status
def test_a_multirun_with_a_failed_job_exits_nonzero_after_its_siblings_ran(sweeps):
    second = sweeps["second"]
    assert second.returncode == 1
    sibling = sweeps["before_resume"] / FAILING.replace("seed=1", "seed=0")
    assert (sibling / "done.json").exists()
    failed = [line for line in second.stderr.splitlines() if line.startswith("lazyq: failed: ")]
    assert len(failed) == 1, second.stderr
    assert failed[0].startswith(f"lazyq: failed: {sweeps['dir'] / FAILING}: IsADirectoryError")
    assert "1 job of this multirun failed" in second.stderr
    # the earlier multirun's jobs are not this one's failures, nor reported again once fixed
    assert "lazyq: failed" not in sweeps["first"].stderr + sweeps["resumed"].stderr


# ------------------------------------------------------------------------------ the job's log
def test_the_job_log_holds_the_table_and_the_console_shows_it_unchanged(sweeps):
    job = sweeps["dir"] / "experiment.n_runs=2,experiment.n_steps=10,policy=random"
    text = (job / "lazyq.log").read_text()
    summary = read(job / "summary.csv")
    for row in summary:
        line = next(line for line in text.splitlines() if line.startswith(row["policy"] + " "))
        assert f"{float(row['mean']):.4f}" in line
        assert line in sweeps["first"].stdout.splitlines()  # the console: the bare table, as printed
    assert f"outputs in {job}" in text
    assert re.search(r"^\[[^]]+\]\[lazyq_torch\.experiments\]\[INFO\] - outputs in ", text, re.M)
    # the console lines carry no logging prefix
    assert not [line for line in sweeps["first"].stdout.splitlines() if "][lazyq_torch" in line]


def test_a_failed_job_log_holds_its_error_and_traceback(sweeps):
    text = (sweeps["before_resume"] / FAILING / "lazyq.log").read_text()
    assert "[ERROR] - lazyq: job " in text and "failed: IsADirectoryError" in text
    assert "Traceback (most recent call last)" in text and "write_csv" in text
    # the traceback stays off the console, the one-line error is there
    assert "Traceback" not in sweeps["second"].stderr
    assert f"lazyq: job {sweeps['dir'] / FAILING} failed: IsADirectoryError" in sweeps["second"].stderr


def job_logging(log_file: Path) -> dict:
    """The app's job logging config (conf/hydra/job_logging/lazyq.yaml), for ``log_file``."""
    text = (Path(CONFIG_DIR) / "hydra" / "job_logging" / "lazyq.yaml").read_text()
    config = yaml.safe_load(text.replace("${hydra.runtime.output_dir}/${hydra.job.name}.log", str(log_file)))
    assert config["handlers"]["file"]["filename"] == str(log_file)
    return config


def test_job_logging_sends_warnings_and_errors_to_the_file_and_the_console(tmp_path, capfd):
    from lazyq_torch.logs import FILE_ONLY, warnings_to_log

    root = logging.getLogger()
    saved = (root.handlers[:], root.level)
    log_file = tmp_path / "lazyq.log"
    try:
        logging.config.dictConfig(job_logging(log_file))
        log = logging.getLogger("lazyq_torch.test")
        with warnings_to_log(), warnings.catch_warnings():
            warnings.simplefilter("always")
            log.info("a table line")
            warnings.warn("set_size=5000 is larger than the memory", UserWarning)
            log.error("lazyq: config error: seed=-1 is not allowed")
            log.error("Traceback (most recent call last): only in the file", extra={FILE_ONLY: True})
    finally:
        for handler in root.handlers[:]:
            handler.close()
            root.removeHandler(handler)
        for handler in saved[0]:
            root.addHandler(handler)
        root.setLevel(saved[1])
    out, err = capfd.readouterr()
    assert out == "a table line\n"
    # the warning as warnings prints it (file:line: category: message, then the source line)
    assert re.match(
        r"\S+test_multirun.py:\d+: UserWarning: set_size=5000 is larger than the memory\n"
        r"  warnings.warn\(.*\)\n",
        err,
    ), err
    assert err.endswith("lazyq: config error: seed=-1 is not allowed\n")
    text = log_file.read_text()
    assert "[INFO] - a table line" in text
    assert "[py.warnings][WARNING]" in text and "set_size=5000 is larger than the memory" in text
    assert "[ERROR] - lazyq: config error" in text and "only in the file" in text


# ------------------------------------------------------------------------------ policy names
def test_the_swept_policy_and_the_baseline_of_its_name_keep_separate_rows(sweeps):
    job = sweeps["dir"] / "experiment.n_runs=2,experiment.n_steps=10,policy=acmommt"
    rows = read(job / "results.csv")
    assert [r["policy"] for r in rows].count("acmommt") == 2  # the swept one, 2 runs
    assert [r["policy"] for r in rows].count("acmommt (baseline)") == 2
    assert {r["policy"] for r in read(job / "summary.csv")} == {"acmommt", "center_of_gravity", "acmommt (baseline)"}
    assert (job / "trajectories_acmommt.png").exists() and (job / "trajectories_acmommt_baseline.png").exists()
    metrics = json.loads((job / "done.json").read_text())["metrics"]
    assert set(metrics) == {
        "performance/policy",
        "performance/baseline/center_of_gravity",
        "performance/baseline/acmommt",
    }


# ------------------------------------------------------------------------------ TensorBoard
def test_tensorboard_hparams_line_up_across_a_policy_sweep(sweeps):
    from test_sweeps import hparams_of

    jobs = {
        policy: sweeps["dir"] / f"experiment.n_runs=2,experiment.n_steps=10,policy={policy}"
        for policy in ("random", "acmommt")
    }
    data = {policy: hparams_of(job / "tensorboard") for policy, job in jobs.items()}
    metrics = {policy: d["metrics"] for policy, d in data.items()}
    assert (
        metrics["random"]
        == metrics["acmommt"]
        == {
            "hparam/performance/policy",
            "hparam/performance/baseline/center_of_gravity",
            "hparam/performance/baseline/acmommt",
        }
    )
    assert data["random"]["experiment"] == data["acmommt"]["experiment"]
    assert {d["values"]["choice.policy"] for d in data.values()} == {"random", "acmommt"}
    # the metric's value is the swept policy's mean of the job's own summary
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    for policy, job in jobs.items():
        acc = EventAccumulator(str(job / "tensorboard"), size_guidance={"scalars": 0})
        acc.Reload()
        mean = next(float(r["mean"]) for r in read(job / "summary.csv") if r["policy"] == policy)
        assert acc.Scalars("hparam/performance/policy")[0].value == pytest.approx(mean, rel=1e-6)
        assert {"policy/observed_fraction", "baseline/acmommt/reward"} <= set(acc.Tags()["scalars"])


# ------------------------------------------------------------------------------ the command line
def imported_modules(*args: str, env: dict | None = None) -> tuple[subprocess.CompletedProcess, set[str]]:
    """Run ``python -X importtime -m lazyq_torch ARGS``; its output and every module it imported."""
    result = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "lazyq_torch", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, **(env or {})},
    )
    modules = {line.rsplit("|", 1)[1].strip() for line in result.stderr.splitlines() if line.startswith("import time:")}
    return result, modules


def test_help_answers_without_importing_torch():
    result, modules = imported_modules("--help")
    assert result.returncode == 0 and result.stdout.startswith("lazyq: ")
    assert "policy: acmommt, center_of_gravity" in result.stdout and "== Config ==" in result.stdout
    assert "hydra" in modules and "torch" not in modules and "lazyq_torch.experiments.common" not in modules


def test_shell_completion_answers_without_importing_torch():
    result, modules = imported_modules("-sc", "query=bash", env={"COMP_LINE": "lazyq policy=lazy_d"})
    assert result.returncode == 0
    assert result.stdout.split() == ["policy=lazy_dyna", "policy=lazy_dyna_count", "policy=lazy_dyna_pessimistic"]
    assert "torch" not in modules


def test_version_is_lazyq_torch_s():
    import lazyq_torch

    result, modules = imported_modules("--version")
    assert result.returncode == 0
    assert result.stdout.startswith(f"lazyq_torch {lazyq_torch.__version__} (torch ")
    assert "torch" not in modules
    pyproject = (Path(__file__).resolve().parent.parent / "pyproject.toml").read_text()
    assert f'version = "{lazyq_torch.__version__}"' in pyproject
