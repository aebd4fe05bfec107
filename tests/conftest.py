"""Shared fixtures: every device-aware test runs on CPU and, when present, on CUDA; ``kernels_off``
runs a test with the compiled kernels disabled; ``isolated_build`` runs a workload against
libraries built for given flags in a cache of its own."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lazyq_torch import native

ROOT = Path(__file__).resolve().parents[1]

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    return request.param


@pytest.fixture
def kernels_off():
    """Run a block with the compiled kernels disabled (every caller takes its torch path)."""
    native.set_enabled(False)
    try:
        yield
    finally:
        native.set_enabled(True)


def run_isolated_build(workload: str, march: str, cflags: str, cache: Path) -> dict:
    """Run ``workload`` (Python source printing one JSON line last) in a fresh interpreter whose
    compiled libraries are built for (``LAZYQ_MARCH``, ``LAZYQ_CFLAGS``) under ``cache``: every
    directory the loader looks in (``native.cache_dirs``) is below it, so nothing built elsewhere
    is loaded. Returns the JSON line; a failed run fails the test with its stderr."""
    (cache / "tmp").mkdir(parents=True)
    env = {
        **os.environ,
        "LAZYQ_MARCH": march,
        "LAZYQ_CFLAGS": cflags,
        "LAZYQ_KERNEL_CACHE": str(cache),
        "XDG_CACHE_HOME": str(cache / "xdg"),
        "TMPDIR": str(cache / "tmp"),
        "LAZYQ_KERNELS": "1",
        "OMP_NUM_THREADS": "1",
        "PYTHONWARNINGS": "error::RuntimeWarning",
    }
    run = subprocess.run(
        [sys.executable, "-c", workload], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, f"{march} {cflags}: {run.stderr[-3000:]}"
    return json.loads(run.stdout.strip().splitlines()[-1])


@pytest.fixture
def isolated_build():
    """:func:`run_isolated_build`: a workload run against libraries built in a cache of its own."""
    return run_isolated_build
