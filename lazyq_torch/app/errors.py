"""Hydra's own errors before any job, as the app's one-line config errors.

An unknown group option, bad override syntax, a key that is not in the config or a missing
config file is ``lazyq: config error: <one line>`` with exit code 2 (:func:`one_line` makes the
line), instead of Hydra's traceback-like report; an error after Hydra has called the job
(:func:`job_started`) is the job's.
"""

from __future__ import annotations

import contextlib
import os
import sys


def one_line(err: BaseException) -> str:
    """An error message (and its cause's, as Hydra prints them) as one line: an indented list under
    a line ending in ``:`` becomes a comma-separated list, the other lines are joined by ``; ``."""
    text = str(err)
    if err.__cause__ is not None and str(err.__cause__) not in text:
        text += "\n" + str(err.__cause__)
    parts: list[str] = []
    listing = False
    for raw in text.splitlines():
        line = raw.strip()
        if not line:
            continue
        if listing and raw[:1].isspace():
            parts[-1] += (" " if parts[-1].endswith(":") else ", ") + line
            continue
        if line.startswith("Config search path:"):  # Hydra's list of where it looked: not the error
            break
        listing = line.endswith(":")
        parts.append(line)
    return "; ".join(part.rstrip(".") if i < len(parts) - 1 else part for i, part in enumerate(parts))


_job_started = False
"""Set when Hydra has composed a job's config and calls the app (errors after that are the job's)."""


def job_started() -> None:
    """Record that Hydra has composed a job's config and called the app: errors from now on are the job's."""
    global _job_started
    _job_started = True


@contextlib.contextmanager
def _hydra_errors_as_config_errors():
    """Hydra's own errors before any job (an unknown group option, bad override syntax, a key that
    is not in the config, a missing config file): ``lazyq: config error: <one line>``, exit code 2.

    Hydra reports them through ``hydra._internal.utils.run_and_report`` (a traceback-like text of
    4 to 22 lines, exit code 1); this wraps that function for the duration of :func:`main`.
    ``HYDRA_FULL_ERROR=1`` keeps Hydra's full report.
    """
    try:
        from hydra._internal import utils as hydra_internal
        from hydra.errors import HydraException
        from omegaconf.errors import OmegaConfBaseException
    except ImportError:  # pragma: no cover - another Hydra layout: its own report
        yield
        return
    original = getattr(hydra_internal, "run_and_report", None)
    if original is None or os.environ.get("HYDRA_FULL_ERROR") == "1":
        yield
        return

    def run_and_report(func):
        def guarded():
            try:
                return func()
            except (HydraException, OmegaConfBaseException) as err:
                if _job_started:
                    raise
                print(f"lazyq: config error: {one_line(err)}", file=sys.stderr, flush=True)
                sys.exit(2)

        return original(guarded)

    hydra_internal.run_and_report = run_and_report
    try:
        yield
    finally:
        hydra_internal.run_and_report = original
