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
    return {"pid": os.getpid(), "parent": os.getppid(), "threads": torch.get_num_threads(),
            "kernels": native.enabled(), "shared": shared, "square": task * task}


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
