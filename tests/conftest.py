"""Shared fixtures: every device-aware test runs on CPU and, when present, on CUDA; ``kernels_off``
runs a test with the compiled kernels disabled."""

from __future__ import annotations

import pytest
import torch

from lazyq_torch import native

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
