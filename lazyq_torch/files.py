"""Writing files into directories that another user may share: job and sweep directories.

A file is never opened by its own name there, which could be another user's symbolic link (or
hard link) to a file of ours: it is written to a fresh temporary file beside it, created with
``O_CREAT | O_EXCL | O_NOFOLLOW`` (so it is a new file of ours, whatever was planted), then
renamed over the target (``os.replace`` replaces a link, never writes through it). A reader sees
the old file or the new one, never half a file. It imports nothing from the rest of the package
(:mod:`lazyq_torch.collect` uses it without torch).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
import time
from collections.abc import Iterator
from typing import IO, Optional, Union

PathLike = Union[str, os.PathLike]

TMP_MARK = ".lazyq-tmp-"
"""Temporary files are named ``.<name>.lazyq-tmp-<pid>-<random>`` beside their target."""

STALE_SECONDS = 24 * 3600
"""A temporary file this old is stale even when a process of its pid exists (pids are reused)."""

_O_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_O_CLOEXEC = getattr(os, "O_CLOEXEC", 0)


@contextlib.contextmanager
def open_atomic(path: PathLike, mode: str = "w", *, newline: Optional[str] = None, fsync: bool = False) -> Iterator[IO]:
    """Write ``path`` atomically, following no link: ``with open_atomic(path) as handle: ...``.

    The handle is a fresh temporary file ``.<name>.lazyq-tmp-<pid>-<random>`` in the target's
    directory (mode 0666 less the umask, as ``open`` gives), renamed over ``path`` when the
    block ends (after an ``fsync`` with ``fsync=True``), and removed if the block raises. What a
    killed writer left is removed by the next write to the same path
    (:func:`remove_stale_temporaries`).

    Args:
        path: the file to (re)place; a link of that name is replaced, not followed.
        mode: ``"w"`` (text) or ``"wb"`` (binary).
        newline: as :func:`open`'s, for text (``""`` for the csv module).
        fsync: flush the bytes to the disk before the rename.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = os.fspath(path)
    directory, name = os.path.split(os.path.abspath(path))
    remove_stale_temporaries(path)
    tmp = os.path.join(directory, f".{name}{TMP_MARK}{os.getpid()}-{secrets.token_hex(6)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _O_NOFOLLOW | _O_CLOEXEC, 0o666)
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"newline": newline, "encoding": "utf-8"})) as handle:
            yield handle
            handle.flush()
            if fsync:
                os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text(path: PathLike, text: str, *, fsync: bool = False) -> None:
    """Write ``text`` (UTF-8) to ``path`` with :func:`open_atomic`."""
    with open_atomic(path, fsync=fsync) as handle:
        handle.write(text)


def remove_stale_temporaries(path: PathLike) -> list[str]:
    """Remove the temporary files that killed writers of ``path`` left behind; return their paths.

    ``.<name>.lazyq-tmp-<pid>-<random>`` is stale when process ``pid`` no longer exists or the
    file is older than :data:`STALE_SECONDS`; a live writer's file is kept, and so is anything
    of that name that is not a regular file (a link is never followed).
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    prefix = f".{os.path.basename(path)}{TMP_MARK}"
    removed = []
    try:
        names = os.listdir(directory)
    except OSError:
        return removed
    now = time.time()
    for entry in names:
        pid_text, _, random_part = entry[len(prefix) :].partition("-")
        if not entry.startswith(prefix) or not pid_text.isdigit() or not random_part:
            continue
        candidate = os.path.join(directory, entry)
        try:
            info = os.lstat(candidate)
        except OSError:
            continue
        if not stat.S_ISREG(info.st_mode) or (_process_alive(int(pid_text)) and now - info.st_mtime < STALE_SECONDS):
            continue
        with contextlib.suppress(OSError):
            os.unlink(candidate)
            removed.append(candidate)
    return removed


def _process_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    if os.name != "posix":  # os.kill(pid, 0) would send CTRL_C_EVENT on Windows: only the age counts
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (OverflowError, OSError):  # another user's live process (PermissionError), or unknowable
        return True
    return True
