"""A multirun with a failed job fails: the Hydra callback :class:`FailedJobs`.

A failed job of a multirun records its error in ``failed.json`` and returns, so that the other
jobs run; when the multirun ends, the callback names each job this multirun saw fail and
:func:`lazyq_torch.app.main` exits with status 1.
"""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig


_FAILED_JOBS: list[tuple[Path, str]] = []
"""(job directory, error) of every job that failed in this process's multirun (see :class:`FailedJobs`)."""


def _failure_states(sweep_dir: Path) -> dict[Path, tuple[int, int, int]]:
    """(inode, size, mtime in ns) of every ``failed.json`` under a sweep directory."""
    states = {}
    for path in Path(sweep_dir).rglob("failed.json"):
        with contextlib.suppress(OSError):
            info = path.stat()
            states[path] = (info.st_ino, info.st_size, info.st_mtime_ns)
    return states


class FailedJobs(Callback):
    """Hydra callback (``hydra.callbacks.failed_jobs``) that makes a multirun with a failed job fail.

    A failed job of a multirun writes ``failed.json`` and returns, so that its siblings run (with
    every launcher: in this process, joblib workers, SLURM, Ray). When the multirun ends, in the
    process that launched it, every ``failed.json`` under the sweep directory that this multirun
    wrote (new, or rewritten, since it started) is a failed job: one line each on stderr (its
    directory and error), and :func:`main` exits with status 1.
    """

    def __init__(self) -> None:
        self._before: dict[Path, tuple[int, int, int]] = {}

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        _FAILED_JOBS.clear()
        self._before = _failure_states(Path(config.hydra.sweep.dir))

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        for path, state in sorted(_failure_states(sweep_dir).items()):
            if self._before.get(path) == state:
                continue  # a failure of an earlier multirun, of a job this one did not run
            try:
                error = str(json.loads(path.read_text()).get("error", "unknown error"))
            except (OSError, ValueError) as err:
                error = f"unreadable failed.json ({err})"
            _FAILED_JOBS.append((path.parent, error.splitlines()[0] if error else "unknown error"))
        if _FAILED_JOBS:
            noun = "job" if len(_FAILED_JOBS) == 1 else "jobs"
            print(
                f"lazyq: {len(_FAILED_JOBS)} {noun} of this multirun failed (failed.json in each holds the "
                f"error, lazyq.log the traceback):",
                file=sys.stderr,
            )
            for job_dir, error in _FAILED_JOBS:
                print(f"lazyq: failed: {job_dir}: {error}", file=sys.stderr)
            sys.stderr.flush()
