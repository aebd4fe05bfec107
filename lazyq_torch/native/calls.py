"""Calling a loaded kernel: its pointer arguments, its status, and a large call split over threads.

:mod:`ctypes` releases the GIL during a call, so :func:`run_parallel` splits a large call over
``torch.get_num_threads()`` Python threads (:func:`n_threads`) of one shared pool;
:func:`torch_threads` sets torch's own intra-op threads for a block (docs/design.md §8).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import os
import threading
from collections.abc import Callable, Iterator
from typing import Optional

import torch

_lock = threading.Lock()
_pool: Optional[concurrent.futures.ThreadPoolExecutor] = None
_pool_size = 0


def pointer(tensor: torch.Tensor) -> ctypes.c_void_p:
    """Address of a contiguous CPU tensor's data for a kernel argument."""
    return ctypes.c_void_p(tensor.data_ptr())


def n_threads() -> int:
    """Threads a large kernel call is split over: torch's intra-op setting."""
    return max(1, torch.get_num_threads())


@contextlib.contextmanager
def torch_threads(n_threads: int | None) -> Iterator[None]:
    """Run the block with ``n_threads`` torch intra-op threads, restoring the setting after.

    None leaves the global setting alone (docs/design.md §8: tiny searches stall with 2 threads when
    another process holds a core).
    """
    if n_threads is None:
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(n_threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def run_parallel(task: Callable[[int, int], None], n_items: int, n_parts: int) -> None:
    """Run ``task(start, stop)`` over ``n_parts`` contiguous slices of ``range(n_items)``.

    One part runs inline; more run on a shared thread pool (the kernels release the GIL).
    """
    global _pool, _pool_size
    n_parts = max(1, min(n_parts, n_items))
    if n_parts == 1:
        task(0, n_items)
        return
    bounds = [n_items * part // n_parts for part in range(n_parts + 1)]
    with _lock:
        if _pool is None or _pool_size < n_parts - 1:
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool = concurrent.futures.ThreadPoolExecutor(max_workers=n_parts - 1, thread_name_prefix="lazyq_kernel")
            _pool_size = n_parts - 1
        pool = _pool
    futures = [pool.submit(task, bounds[part], bounds[part + 1]) for part in range(1, n_parts)]
    task(bounds[0], bounds[1])
    for future in futures:
        future.result()


def _after_fork_in_child() -> None:
    """A forked process (parallel sweeps) has none of the parent's pool threads: start afresh."""
    global _pool, _pool_size, _lock
    _pool, _pool_size, _lock = None, 0, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def check(status: int, name: str) -> None:
    """Raise ``MemoryError`` unless a kernel's status is 0 (its work buffers did not allocate)."""
    if status != 0:
        raise MemoryError(f"lazyq_torch kernel {name} could not allocate its work buffers")
