"""A job's directory: where Hydra puts it, whether the app may write into it, one runner at a time.

A multirun's job directories may be shared with other users and other runners: the app writes
nothing outside the sweep directory or through a link planted there
(:func:`check_job_directory`, :func:`_remove_old_tree`), and runs each job under an OS lock
(:func:`job_lock`) so that two sweeps into one directory run every job once.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import stat
import sys
from pathlib import Path
from typing import Optional


def _hydra_runtime() -> tuple[Optional[Path], list[str], bool]:
    """(job output dir, task overrides, is multirun) of the current Hydra job, or (None, [], False)."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        hydra_cfg = HydraConfig.get()
    except (ImportError, ValueError):
        return None, [], False
    return (Path(hydra_cfg.runtime.output_dir), list(hydra_cfg.overrides.task), hydra_cfg.mode == RunMode.MULTIRUN)


def _sweep_dir() -> Optional[Path]:
    """The current multirun's sweep directory (``hydra.sweep.dir``), or None outside one."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(str(HydraConfig.get().sweep.dir))
    except (ImportError, ValueError):
        return None


LOCK_NAME = ".lazyq.lock"
"""The job lock's file in a job directory (see :func:`job_lock`)."""


class UnsafeJobDirectory(RuntimeError):
    """A job directory the app must not write into: outside its sweep directory, a link, or
    holding another user's link where the job lock goes (see :func:`check_job_directory`)."""


def check_job_directory(out_dir: Path, sweep_dir: Path) -> None:
    """Raise :class:`UnsafeJobDirectory` unless ``out_dir`` lies inside ``sweep_dir`` (or is it: a
    multirun without overrides), as written (``..`` resolved) and on disk (links resolved), and
    is not itself a link.

    A job's directory is ``<sweep dir>/<its overrides>``, so an override value with ``..``
    (``+zz=../../../../victim``) would put it, and the deletion of its old outputs, elsewhere.
    """
    job, sweep = os.path.abspath(out_dir), os.path.abspath(sweep_dir)
    real_job, real_sweep = os.path.realpath(job), os.path.realpath(sweep)
    for inner, outer in ((job, sweep), (real_job, real_sweep)):
        if os.path.commonpath([inner, outer]) != outer:
            raise UnsafeJobDirectory(
                f"job directory {out_dir} is not inside its sweep directory {sweep_dir} "
                f"(an override value with '..', or a link?): not running it"
            )
    if os.path.islink(job):
        raise UnsafeJobDirectory(f"job directory {out_dir} is a symbolic link: not running it")


def _remove_old_tree(path: Path) -> None:
    """Remove the directory ``path`` of old outputs and all it holds, following no link out of it
    (a link of that name is removed, not its target)."""
    if os.path.islink(path) or (os.path.lexists(path) and not os.path.isdir(path)):
        path.unlink()
    else:
        shutil.rmtree(path, ignore_errors=True)  # never follows a link inside (rmtree.avoids_symlink_attacks)


@contextlib.contextmanager
def job_lock(out_dir: Path):
    """Hold an exclusive OS lock (``fcntl.flock``) on ``<out_dir>/.lazyq.lock`` for one runner.

    A second runner of the same job directory prints one line saying which process holds it and
    waits; the kernel releases the lock when its holder exits or dies, so a killed runner never
    leaves the job locked. The holder's pid is written into the file (for that line only).
    The lock is opened without following a link (``O_NOFOLLOW``) and must be a regular file with
    one name (no hard link to another file), else :class:`UnsafeJobDirectory`: nothing outside
    the job directory is ever written.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # not POSIX (Windows): run unlocked, and say so
        print(f"lazyq: no fcntl on this platform: {out_dir} is run without a job lock", file=sys.stderr, flush=True)
        yield
        return
    flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0)
    try:
        handle = os.open(out_dir / LOCK_NAME, flags | getattr(os, "O_NONBLOCK", 0), 0o644)
    except OSError as error:
        why = "is a symbolic link" if os.path.islink(out_dir / LOCK_NAME) else f"cannot be opened ({error.strerror})"
        raise UnsafeJobDirectory(f"{out_dir / LOCK_NAME} {why}: not running the job") from None
    info = os.fstat(handle)
    if not stat.S_ISREG(info.st_mode) or info.st_nlink != 1:
        os.close(handle)
        raise UnsafeJobDirectory(
            f"{out_dir / LOCK_NAME} is not a regular file of one name (a hard link to "
            f"another file?): not running the job"
        )
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(handle, 32, 0).decode(errors="replace").strip()
            who = f"process {holder}" if holder.isdigit() else "another process"
            print(
                f"lazyq: {out_dir} is being run by another runner ({who} holds {LOCK_NAME}); waiting for it to finish",
                flush=True,
            )
            fcntl.flock(handle, fcntl.LOCK_EX)
        os.ftruncate(handle, 0)
        os.pwrite(handle, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(handle)  # releases the lock
