"""Sweep workers (lazyq_torch/experiments/parallel.py): not forked from the parent, and running
with the parent's settings."""

from __future__ import annotations

import os
import warnings

import pytest
import torch

from lazyq_torch import native
from lazyq_torch.experiments.parallel import map_unordered, start_method


def _report(shared, task):
    """What a worker sees: its process, torch threads, kernel setting, and the shared value."""
    return {
        "pid": os.getpid(),
        "parent": os.getppid(),
        "threads": torch.get_num_threads(),
        "kernels": native.enabled(),
        "shared": shared,
        "square": task * task,
    }


def test_workers_are_not_forked_and_take_the_parents_settings():
    assert start_method() in ("forkserver", "spawn")
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    native.set_enabled(False)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # Python 3.12+: a fork of a threaded process warns
            results = dict(map_unordered(_report, {"memory": torch.arange(5)}, range(6), workers=2))
    finally:
        native.set_enabled(True)
        torch.set_num_threads(previous)
    assert sorted(results) == list(range(6)) and all(r["square"] == t * t for t, r in results.items())
    assert all(r["pid"] != os.getpid() for r in results.values())
    # a forkserver's children are not the parent's: nothing of this process's threads or locks
    assert all(r["parent"] != os.getpid() for r in results.values()) or start_method() == "spawn"
    assert all(r["threads"] == 1 and r["kernels"] is False for r in results.values())
    assert all(torch.equal(r["shared"]["memory"], torch.arange(5)) for r in results.values())


def test_one_worker_runs_in_order_here():
    results = list(map_unordered(_report, "s", [3, 1, 2], workers=1))
    assert [t for t, _ in results] == [3, 1, 2] and all(r["pid"] == os.getpid() for _, r in results)


def test_a_failing_cell_fails_the_sweep():
    with pytest.raises(TypeError):
        list(map_unordered(_report, None, ["a", "b"], workers=2))


def test_a_small_sweep_runs_here_and_a_large_one_on_the_cpus(monkeypatch):
    """Workers cost seconds to start: below SERIAL_WORK robot-steps a sweep runs in this process,
    above it on one worker per CPU (one torch thread each); LAZYQ_SWEEP_WORKERS overrides both."""
    from lazyq_torch.experiments.fig6_8 import SERIAL_WORK, sweep_workers

    monkeypatch.delenv("LAZYQ_SWEEP_WORKERS", raising=False)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    with native.torch_threads(1):
        assert sweep_workers(8, work=SERIAL_WORK - 1) == 1
        assert sweep_workers(8, work=SERIAL_WORK) == 4
        assert sweep_workers(3, work=10 * SERIAL_WORK) == 3
        assert sweep_workers(8) == 4  # no estimate: the CPUs
        monkeypatch.setenv("LAZYQ_SWEEP_WORKERS", "2")
        assert sweep_workers(8, work=1) == 2
    with native.torch_threads(2):
        monkeypatch.delenv("LAZYQ_SWEEP_WORKERS")
        assert sweep_workers(8, work=10 * SERIAL_WORK) == 1  # threads would compete with workers
