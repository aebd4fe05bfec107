"""Independent cells of a sweep on worker processes, started without ``fork``.

The workers come from a ``forkserver`` (``spawn`` where there is none): a clean process that
imports nothing but :mod:`multiprocessing`, so no worker inherits the parent's threads (torch's,
TensorBoard's writer, the kernels' pool), and Python 3.12+ has no reason to warn that "use of
fork() may lead to deadlocks". What the cells share is pickled once per worker (the
initializer); each worker then runs with the parent's torch thread count and kernel setting, so
a cell's result is the same in a worker as in the parent, and the rows of a parallel sweep are
those of a serial one (tested).
"""

from __future__ import annotations

import multiprocessing
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

import torch

Task = TypeVar("Task")

_WORKER: dict[str, Any] = {}


def start_method() -> str:
    """``forkserver`` where the platform has it (Linux, macOS), else ``spawn``."""
    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"


def _initialize(function: Callable, shared: Any, n_threads: int, kernels: bool) -> None:
    from tqdm import tqdm

    from lazyq_torch import native

    # A worker's (disabled) progress bars need no lock shared between processes: tqdm's default
    # is a named semaphore, which a worker stopped by the pool would leave registered.
    tqdm.set_lock(threading.RLock())
    torch.set_num_threads(n_threads)
    native.set_enabled(kernels)
    _WORKER["call"] = (function, shared)


def _call(task: Any) -> tuple[Any, Any]:
    function, shared = _WORKER["call"]
    return task, function(shared, task)


def map_unordered(
    function: Callable[[Any, Task], Any], shared: Any, tasks: Iterable[Task], workers: int
) -> Iterator[tuple[Task, Any]]:
    """Yield ``(task, function(shared, task))`` for every task, in completion order.

    With ``workers <= 1`` every task runs here, in order. Otherwise ``function`` (a module-level
    function) and ``shared`` must pickle; tasks are handed out in the order given (put the
    longest first).
    """
    tasks = list(tasks)
    if workers <= 1 or len(tasks) <= 1:
        for task in tasks:
            yield task, function(shared, task)
        return
    from lazyq_torch import native

    context = multiprocessing.get_context(start_method())
    with context.Pool(
        min(workers, len(tasks)),
        initializer=_initialize,
        initargs=(function, shared, torch.get_num_threads(), native.enabled()),
    ) as pool:
        yield from pool.imap_unordered(_call, tasks)
        pool.close()  # every result is in: let the workers exit on their own
        pool.join()


__all__ = ["map_unordered", "start_method"]
