"""Every bad input of the app is one line with exit code 2, before any work, within 10 s.

A memory that does not fit its job (another situation dimension, too few entries, no counts), a
lazy policy's ``situation_dim`` beyond the memory, sizes whose allocation cannot succeed, more
threads than the machine has, unknown ``+key=`` overrides and mistyped values, and Hydra's own
errors (an unknown group option, bad override syntax, a key that is not in the config).

"One line" counts the non-empty lines of stderr (``line.strip()`` non-empty): exactly one, and it
starts with ``lazyq: config error: ``. "Within 10 s" is the CPU time (user + system) of the app's
process, which a loaded machine does not stretch (importing torch alone takes 3 s of CPU and, on a
shared 2-core machine, up to 20 s of wall time); the wall time is bounded by a 60 s timeout (a hang).
"""

from __future__ import annotations

import re
import resource
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from lazyq_torch.app import CONFIG_DIR, one_line
from lazyq_torch.config import ConfigError, validate
from lazyq_torch.memory import LazyMemory, explore
from lazyq_torch.policies import RandomPolicy
from lazyq_torch.sim import CMOMMT

SECONDS = 10.0
"""The most CPU time a refusal may take, from the command's start to its exit."""

SMALL = ("experiment.n_runs=2", "experiment.n_steps=5")
"""Keeps a job short where today's code would run it (so the test fails fast on it)."""


def run(*args: str) -> tuple[subprocess.CompletedProcess, float]:
    """The app's result and its CPU seconds (user + system, of the child process)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    result = subprocess.run([sys.executable, "-m", "lazyq_torch", *args], capture_output=True, text=True, timeout=60)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return result, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def lazyq(tmp_path: Path, *overrides: str) -> tuple[subprocess.CompletedProcess, float]:
    return run(f"hydra.run.dir={tmp_path / 'run'}", *overrides)


def assert_refused(tmp_path: Path, overrides: tuple[str, ...], *fragments: str) -> str:
    """Exit code 2, one non-empty stderr line (the config error naming ``fragments``), within 10 s,
    and no output of the job in its directory (refused before any work)."""
    result, seconds = lazyq(tmp_path, *overrides)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2, (result.returncode, result.stderr[-3000:])
    assert len(lines) == 1, result.stderr[-3000:]
    assert lines[0].startswith("lazyq: config error: "), lines[0]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    assert seconds < SECONDS, f"refused after {seconds:.1f} s of CPU time"
    run = tmp_path / "run"
    written = sorted(p.relative_to(run).as_posix() for p in run.rglob("*") if p.is_file()) if run.exists() else []
    assert [p for p in written if not p.startswith(".hydra/") and not p.endswith(".log")] == [], written
    return lines[0]


def composed(*overrides: str):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def refused_in_process(overrides: tuple[str, ...], *fragments: str) -> str:
    """The app's config check in this process: a ConfigError whose message (the app's line after
    ``lazyq: config error: ``) is one line naming ``fragments``. A subprocess test of the same
    error family checks the exit code, the one stderr line and the CPU time."""
    with pytest.raises(ConfigError) as caught:
        validate(composed(*overrides))
    message = str(caught.value)
    assert "\n" not in message and message.strip() == message and message, message
    for fragment in fragments:
        assert fragment in message, message
    return message


# ------------------------------------------------------------------------------ memories that do not fit the job
@pytest.fixture(scope="module")
def memories(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("memories")
    made = {}
    # D = 16 (8 sectors per ring) where the job's world has D = 32.
    made["dim16"] = folder / "dim16.safetensors"
    explore(CMOMMT(1, 1, 15, arena_radius=1.5, n_sectors=8, static_targets=True, seed=1), RandomPolicy(0.05), 40).save(
        made["dim16"]
    )
    full = explore(CMOMMT(1, 1, 15, arena_radius=1.5, static_targets=True, seed=1), RandomPolicy(0.05), 40)
    made["n40"] = folder / "n40.safetensors"
    full.save(made["n40"])
    made["no_counts"] = folder / "no_counts.safetensors"
    LazyMemory(
        situations=full.situations, actions=full.actions, next_situations=full.next_situations, utilities=full.utilities
    ).save(made["no_counts"])
    return made


def test_a_memory_of_another_dimension_is_one_line(tmp_path, memories):
    assert_refused(
        tmp_path,
        ("policy=lazy_q", f"memory.path={memories['dim16']}", *SMALL),
        "memory.path=",
        "situation dimension 32",
        "this file's is 16",
    )


def test_a_memory_with_too_few_entries_is_one_line(memories):
    # the app's exit code 2 and one line for a memory that does not fit: the test above
    refused_in_process(
        (
            "experiment=fig9",
            f"memory.path={memories['n40']}",
            "experiment.n_runs=2",
            "experiment.n_runs_lazy=1",
            "experiment.n_steps=5",
        ),
        "memory.path=",
        "at least 900 entries",
        "this file has 40",
    )


def test_a_memory_without_counts_for_a_count_utility_is_one_line(memories):
    refused_in_process(
        ("policy=lazy_count", f"memory.path={memories['no_counts']}", *SMALL),
        "policy.utility='count' is not allowed",
        "counts",
        "counts: no",
    )


def test_a_memory_of_enough_entries_is_accepted(memories):
    validate(composed("experiment=fig9", f"memory.path={memories['n40']}", "experiment.memory_sizes=[20,40]"))


def test_situation_dim_beyond_the_memory_is_one_line(tmp_path):
    assert_refused(tmp_path, ("policy=lazy_q", "policy.situation_dim=64", *SMALL), "policy.situation_dim=64")


def test_situation_dim_beyond_a_memory_file_names_the_file(memories):
    with pytest.raises(
        ConfigError,
        match=r"^policy\.situation_dim=20 is not allowed: must be in \[1, 16\].*"
        r"memory\.path=",
    ):
        validate(
            composed("policy=lazy_q", "policy.situation_dim=20", "sim.n_sectors=8", f"memory.path={memories['dim16']}")
        )


# ------------------------------------------------------------------------------ sizes and threads
def test_a_number_of_steps_whose_records_cannot_fit_is_one_line(tmp_path):
    line = assert_refused(
        tmp_path,
        ("experiment.n_steps=1000000000000",),
        "experiment.n_steps=1000000000000 is not allowed",
        "bytes available",
    )
    assert re.search(r"\(at most \d+ steps\)", line), line


def test_the_steps_of_a_part_are_bounded_too():
    with pytest.raises(ConfigError, match=r"^experiment\.fig9\.n_steps=1000000000000 .*at most \d+ steps"):
        validate(composed("experiment=beyond", "experiment.fig9.n_steps=1000000000000"))


def test_more_threads_than_the_machine_has_is_one_line(tmp_path):
    import os

    assert_refused(
        tmp_path,
        ("n_threads=100000",),
        "n_threads=100000 is not allowed",
        f"at most the {os.cpu_count()} CPUs of this machine",
    )


def test_as_many_threads_as_the_machine_has_are_accepted():
    import os

    validate(composed(f"n_threads={os.cpu_count()}"))
    validate(composed("n_threads=null"))


# ------------------------------------------------------------------------------ unknown keys, mistyped values
UNKNOWN_AND_MISTYPED = [
    ("+foo=1", "foo=1 is not allowed: the config has no such option"),
    ("+sim.foo=1", "sim.foo=1 is not allowed: lazyq_torch.sim.CMOMMT has no argument foo"),
    ("+experiment.foo=1", "experiment.foo=1 is not allowed: experiment has no such option"),
    ("+memory.sim.foo=1", "memory.sim.foo=1 is not allowed"),
    ("memory.save=banana", "memory.save='banana' is not allowed: must be true or false"),
    ("tensorboard=banana", "tensorboard='banana' is not allowed: must be true or false"),
    ("sim.static_targets=maybe", "sim.static_targets='maybe' is not allowed: must be true or false"),
]


@pytest.mark.parametrize(
    "override, fragment",
    [
        # an unknown key and a mistyped value through the app; every case in process below, and
        # through the app with -m slow
        pytest.param(*case, marks=[] if case[0] in ("+foo=1", "memory.save=banana") else [pytest.mark.slow])
        for case in UNKNOWN_AND_MISTYPED
    ],
)
def test_unknown_keys_and_mistyped_values_are_one_line(tmp_path, override, fragment):
    assert_refused(tmp_path, (override, *SMALL), fragment)


@pytest.mark.parametrize("override, fragment", UNKNOWN_AND_MISTYPED)
def test_unknown_keys_and_mistyped_values_are_one_line_in_process(override, fragment):
    refused_in_process((override, *SMALL), fragment)


@pytest.mark.parametrize(
    "override, match",
    [
        ("+policy.foo=1", r"^policy\.foo=1 is not allowed: lazyq_torch\.policies\.RandomPolicy has no argument foo"),
        ("+experiment.policies.acmommt.foo=1", r"^experiment\.policies\.acmommt\.foo=1 is not allowed"),
        ("+memory.policy.foo=1", r"^memory\.policy\.foo=1 is not allowed"),
        ("+memory.foo=1", r"^memory\.foo=1 is not allowed: memory has no such option"),
        ("sim.n_robots=ten", r"^sim\.n_robots='ten' is not allowed: must be an integer"),
        ("policy.p_change=often", r"^policy\.p_change='often' is not allowed: must be a number"),
        ("memory.n_steps=many", r"^memory\.n_steps='many' is not allowed: must be an integer in \[1, inf\)"),
    ],
)
def test_unknown_keys_and_mistyped_values_anywhere_name_the_key(override, match):
    with pytest.raises(ConfigError, match=match):
        validate(composed(override))


# ------------------------------------------------------------------------------ Hydra's own errors
HYDRA_ERRORS = [
    ("policy=nope", "Could not find 'policy/nope'; Available options in 'policy': acmommt, center_of_gravity"),
    ("experiment=nope", "Could not find 'experiment/nope'"),
    ("sim.arena_radius=(", "Error parsing override 'sim.arena_radius=('"),
    ("sim.arena_radus=3", "Could not override 'sim.arena_radus'"),
    ("~sim.nothing", "sim.nothing"),
]


@pytest.mark.parametrize(
    "override, fragment",
    [
        # a multi-line listing and a key not in the config through the app; every case in process
        # below, and through the app with -m slow
        pytest.param(*case, marks=[] if case[0] in ("policy=nope", "sim.arena_radus=3") else [pytest.mark.slow])
        for case in HYDRA_ERRORS
    ],
)
def test_hydras_own_errors_are_one_line(tmp_path, override, fragment):
    assert_refused(tmp_path, (override,), fragment)


@pytest.mark.parametrize("override, fragment", HYDRA_ERRORS)
def test_hydras_own_errors_are_one_line_in_process(override, fragment):
    """Hydra's exception for the override, as the app prints it (:func:`one_line`)."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    with pytest.raises((HydraException, OmegaConfBaseException)) as caught:
        composed(override)
    line = one_line(caught.value)
    assert "\n" not in line and line.strip() == line, line
    assert fragment in line, line


def test_a_sweep_of_an_unknown_option_is_one_line(tmp_path):
    result, seconds = run("-m", f"hydra.sweep.dir={tmp_path / 'sweep'}", "aggregator=min,median")
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2 and len(lines) == 1, result.stderr[-3000:]
    assert "Could not find 'aggregator/median'" in lines[0] and seconds < SECONDS
    assert not (tmp_path / "sweep").exists() or not any((tmp_path / "sweep").rglob("results.csv"))


def test_one_line_joins_an_indented_list_and_drops_the_search_path():
    error = ValueError(
        "In 'config': Could not find 'policy/x'\n\nAvailable options in 'policy':\n\ta\n\tb\n"
        "Config search path:\n\tprovider=hydra"
    )
    assert one_line(error) == "In 'config': Could not find 'policy/x'; Available options in 'policy': a, b"


def test_a_job_error_after_the_config_is_not_a_config_error(tmp_path):
    """An error inside the job keeps its traceback and exit code 1 (exit code 2 is the config's)."""
    result, _ = lazyq(tmp_path, "experiment.runner=lazyq_torch.experiments.compare.no_such_runner", *SMALL)
    assert result.returncode == 1, result.stderr[-3000:]
    assert "Traceback" in result.stderr and "lazyq: config error" not in result.stderr


def test_a_hydra_error_once_hydra_has_called_the_job_is_the_jobs(monkeypatch, capsys):
    """Before any job, Hydra's (and OmegaConf's) errors are one-line config errors, exit code 2; once
    Hydra has called the job's task, such an error raised inside the job keeps Hydra's report, exit
    code 1 (the task marks the start before its first check, in the module that reads the mark)."""
    from hydra._internal import utils as hydra_internal
    from hydra.errors import HydraException

    from lazyq_torch.app import errors
    from lazyq_torch.app.job import _hydra_main

    def failing():
        raise HydraException("inside the job")

    monkeypatch.delenv("HYDRA_FULL_ERROR", raising=False)
    monkeypatch.setattr(errors, "_job_started", False)
    with errors._hydra_errors_as_config_errors(), pytest.raises(SystemExit) as exited:
        hydra_internal.run_and_report(failing)
    assert exited.value.code == 2
    assert "lazyq: config error: inside the job" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # the task, given a config it refuses: the job has started
        _hydra_main(composed("sim.arena_radius=-2"))
    assert errors._job_started
    capsys.readouterr()
    with errors._hydra_errors_as_config_errors(), pytest.raises(SystemExit) as exited:
        hydra_internal.run_and_report(failing)
    assert exited.value.code == 1
    report = capsys.readouterr().err
    assert "inside the job" in report and "lazyq: config error" not in report, report
