"""The kernel cache: the directories libraries are built in and loaded from, and what makes one
trusted (docs/design.md §8, docs/guarantees.md "Compiled kernels").

The directories, in order (:func:`cache_dirs`): ``$LAZYQ_KERNEL_CACHE``, else
``$XDG_CACHE_HOME/lazyq_torch`` or ``~/.cache/lazyq_torch``, else
``<tmp>/lazyq_torch_kernels_<uid>``, else a private temporary directory of the process. A
:class:`_CacheDir` is opened with ``O_DIRECTORY | O_NOFOLLOW`` and checked with ``fstat`` (this
user's, writable by nobody else); a library in it is opened with ``O_NOFOLLOW``, checked the same
way and, on Linux, loaded through ``/proc/self/fd``, so a directory swapped after the check is
never used. A build runs in its own ``.lazyq-build-*`` directory and is renamed into place; one
a killed build left is removed by the next.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import errno
import hashlib
import os
import platform
import secrets
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

from lazyq_torch.files import _process_alive


def _uid() -> int:
    return os.getuid() if hasattr(os, "getuid") else -1


_O_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_O_DIRECTORY = getattr(os, "O_DIRECTORY", 0)
_O_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_O_NONBLOCK = getattr(os, "O_NONBLOCK", 0)
_BY_FD = bool(_O_NOFOLLOW and _O_DIRECTORY) and {os.open, os.mkdir, os.rename, os.stat} <= os.supports_dir_fd
"""Every check on an open descriptor (POSIX): what is checked is what is used."""
_FD_PATHS = _BY_FD and sys.platform.startswith("linux") and os.path.isdir("/proc/self/fd")
"""A library is loaded through ``/proc/self/fd/<directory's descriptor>/<file>`` (Linux)."""

_BUILD_MARK = ".lazyq-build-"
_MKDTEMP_CHARACTERS = set("abcdefghijklmnopqrstuvwxyz0123456789_")
_STALE_BUILD_SECONDS = 30 * 60
"""A build directory this old is stale whatever its pid says: a compile is killed after 300 s."""


class _Untrusted(Exception):
    """Why a cache directory or a library in it may not be used."""


def _why_untrusted(info: os.stat_result, *, directory: bool) -> Optional[str]:
    """Why a directory or file (its ``fstat``) may not be trusted with a library, or None: it must
    be a directory (or a regular file) owned by this user and writable by nobody else."""
    if directory and not stat.S_ISDIR(info.st_mode):
        return "not a directory"
    if not directory and not stat.S_ISREG(info.st_mode):
        return "not a regular file"
    if _uid() >= 0 and info.st_uid != _uid():
        return f"owned by uid {info.st_uid}, not by this user (uid {_uid()})"
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"writable by group or others (mode {stat.S_IMODE(info.st_mode):o})"
    return None


def _insecure_ancestor(path: Path) -> Optional[str]:
    """Where no descriptor pins what is loaded: why another user could swap ``path`` or one of its
    ancestors (one of theirs, or one writable by group or others and not sticky), or None."""
    for ancestor in Path(os.path.realpath(path)).parents:
        info = os.stat(ancestor)
        if _uid() >= 0 and info.st_uid not in (0, _uid()):
            return f"its ancestor {ancestor} is owned by uid {info.st_uid}"
        if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not info.st_mode & stat.S_ISVTX:
            return f"its ancestor {ancestor} is writable by group or others and not sticky"
    return None


class _CacheDir:
    """A cache directory checked on an open descriptor (``O_DIRECTORY | O_NOFOLLOW``, then
    ``fstat``): everything in it is reached relative to that descriptor, so a directory swapped
    after the check is never used. Where descriptors cannot be used (``_BY_FD`` false) it is
    checked by path, and ``fd`` is -1."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path, self.fd = path, fd

    @classmethod
    def open(cls, directory: Path, *, create: bool, follow: bool) -> "_CacheDir":
        """Raises FileNotFoundError when it is missing (and not ``create``), :class:`_Untrusted`
        when it may not be used, OSError when it cannot be made. ``follow``: the directory may be
        named through a symbolic link (the user's own ``$LAZYQ_KERNEL_CACHE``); the default
        places never are (another user's link in the temporary directory must not redirect)."""
        path = Path(os.path.realpath(directory) if follow else os.path.abspath(directory))
        if create and not os.path.lexists(path):
            for missing in [*reversed([p for p in path.parents if not os.path.lexists(p)]), path]:
                with contextlib.suppress(FileExistsError):
                    os.mkdir(missing, 0o700)  # as the XDG spec asks of $XDG_CACHE_HOME, whatever the umask
        if not _BY_FD:
            if not os.path.lexists(path):
                raise FileNotFoundError(errno.ENOENT, "missing", str(path))
            if os.path.islink(path):
                raise _Untrusted("a symbolic link")
            problem = _why_untrusted(os.stat(path), directory=True) or _insecure_ancestor(path)
            if problem:
                raise _Untrusted(problem)
            return cls(path, -1)
        try:
            fd = os.open(path, os.O_RDONLY | _O_DIRECTORY | _O_NOFOLLOW | _O_CLOEXEC | _O_NONBLOCK)
        except FileNotFoundError:
            raise
        except OSError as error:
            if not os.path.lexists(path):  # an ancestor is not a directory: nothing there
                raise FileNotFoundError(errno.ENOENT, "missing", str(path)) from None
            raise _Untrusted(
                "a symbolic link"
                if os.path.islink(path)
                else "not a directory"
                if error.errno == errno.ENOTDIR
                else f"cannot open it ({error.strerror})"
            ) from None
        try:
            problem = _why_untrusted(os.fstat(fd), directory=True)
            if problem is None and not _FD_PATHS:  # loaded by path: nobody else may swap an ancestor
                problem = _insecure_ancestor(path)
            if problem is None and _FD_PATHS and not _same_file(f"/proc/self/fd/{fd}", os.fstat(fd)):
                problem = "/proc/self/fd does not show it"
        except BaseException:
            os.close(fd)
            raise
        if problem:
            os.close(fd)
            raise _Untrusted(problem)
        return cls(path, fd)

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def __enter__(self) -> "_CacheDir":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _at(self, name: str) -> dict:
        return {"dir_fd": self.fd} if self.fd >= 0 else {}

    def _name(self, name: str) -> str:
        return name if self.fd >= 0 else str(self.path / name)

    def _remove_tree(self, name: str) -> None:
        """Remove the directory ``name`` of this one and all it holds, following no link."""
        if self.fd >= 0 and sys.version_info >= (3, 11):  # shutil.rmtree's dir_fd
            shutil.rmtree(name, ignore_errors=True, dir_fd=self.fd)
        else:
            shutil.rmtree(self.path / name, ignore_errors=True)

    def has(self, name: str) -> bool:
        """Whether an entry of that name exists (of any kind, a link included)."""
        try:
            os.stat(self._name(name), follow_symlinks=False, **self._at(name))
        except FileNotFoundError:
            return False
        return True

    def load(self, filename: str) -> Optional[ctypes.CDLL]:
        """The library ``filename`` of this directory, or None when there is none. It is opened
        without following a link and checked on its descriptor (a regular file of this user's
        that nobody else may write), then loaded through the directory's descriptor, which no
        other user can swap (nor the file in it: the directory is this user's and theirs to
        write alone). Raises :class:`_Untrusted` when a file of that name may not be loaded."""
        if self.fd < 0:
            try:
                problem = _why_untrusted(os.lstat(self.path / filename), directory=False)
            except FileNotFoundError:
                return None
            if problem:
                raise _Untrusted(problem)
            return ctypes.CDLL(str(self.path / filename))
        try:
            fd = os.open(filename, os.O_RDONLY | _O_NOFOLLOW | _O_CLOEXEC | _O_NONBLOCK, dir_fd=self.fd)
        except FileNotFoundError:
            return None
        except OSError as error:
            link = stat.S_ISLNK(os.stat(filename, dir_fd=self.fd, follow_symlinks=False).st_mode)
            raise _Untrusted("a symbolic link" if link else f"cannot open it ({error.strerror})") from None
        try:
            info = os.fstat(fd)
            problem = _why_untrusted(info, directory=False)
            if problem:
                raise _Untrusted(problem)
            through = f"/proc/self/fd/{self.fd}/{filename}" if _FD_PATHS else str(self.path / filename)
            if not _same_file(through, info):
                raise _Untrusted("it changed while it was checked")
            lib = ctypes.CDLL(through)
        finally:
            os.close(fd)
        lib._name = str(self.path / filename)  # the name it is known by (its repr), not the descriptor
        return lib

    def remove_stale_builds(self) -> list[str]:
        """Remove the build directories that killed builds left here; return their names.

        A build runs in ``.lazyq-build-<pid>-<host>-<random>``, removed when it ends; one is
        stale when it is older than :data:`_STALE_BUILD_SECONDS` or its process (on this host)
        is gone. So are the ``tmpXXXXXXXX`` directories of older versions older than that.
        """
        removed = []
        now = time.time()
        for name in os.listdir(self.fd if self.fd >= 0 else self.path):
            legacy = len(name) == 11 and name.startswith("tmp") and set(name[3:]) <= _MKDTEMP_CHARACTERS
            if not (name.startswith(_BUILD_MARK) or legacy):
                continue
            try:
                info = os.stat(self._name(name), follow_symlinks=False, **self._at(name))
            except FileNotFoundError:
                continue
            if not stat.S_ISDIR(info.st_mode):
                continue
            old = now - info.st_mtime > _STALE_BUILD_SECONDS
            pid, host = (name[len(_BUILD_MARK) :].split("-") + ["", ""])[:2] if not legacy else ("", "")
            dead = pid.isdigit() and host == _host_tag() and not _process_alive(int(pid))
            if old or dead:
                self._remove_tree(name)
                removed.append(name)
        return removed

    def build(self, filename: str, command: Sequence[str]) -> ctypes.CDLL:
        """Compile ``filename`` here with ``command`` + ``-o <output>`` and load it.

        The compiler writes into a fresh build directory (mode 0700) made relative to this
        directory's descriptor; the output is then checked on its descriptor there (a regular
        file of this user's), made mode 0755 and renamed into place (atomic: concurrent builders
        never see half a file). The build directory is removed however the build ends; one a
        killed build left is removed by the next build (:meth:`remove_stale_builds`).
        """
        self.remove_stale_builds()
        scratch = f"{_BUILD_MARK}{os.getpid()}-{_host_tag()}-{secrets.token_hex(4)}"
        os.mkdir(self._name(scratch), 0o700, **self._at(scratch))
        try:
            output = self.path / scratch / filename
            result = subprocess.run([*command, "-o", str(output)], capture_output=True, text=True, timeout=300)
            if result.returncode != 0:
                raise RuntimeError(f"{command[0]} failed:\n{result.stderr[-2000:]}")
            if self.fd >= 0:
                scratch_fd = os.open(scratch, os.O_RDONLY | _O_DIRECTORY | _O_NOFOLLOW | _O_CLOEXEC, dir_fd=self.fd)
                try:
                    fd = os.open(filename, os.O_RDONLY | _O_NOFOLLOW | _O_CLOEXEC | _O_NONBLOCK, dir_fd=scratch_fd)
                    try:
                        if not stat.S_ISREG(os.fstat(fd).st_mode):
                            raise RuntimeError(f"{command[0]} did not write a regular file")
                        os.fchmod(fd, 0o755)  # whatever the umask: writable by this user only
                    finally:
                        os.close(fd)
                    os.rename(filename, filename, src_dir_fd=scratch_fd, dst_dir_fd=self.fd)
                finally:
                    os.close(scratch_fd)
            else:
                os.chmod(output, 0o755)
                os.replace(output, self.path / filename)
        finally:
            self._remove_tree(scratch)
        lib = self.load(filename)
        if lib is None:
            raise RuntimeError(f"{self.path / filename} vanished after its build")
        return lib


def _same_file(path: str, info: os.stat_result) -> bool:
    try:
        seen = os.stat(path)
    except OSError:
        return False
    return (seen.st_dev, seen.st_ino) == (info.st_dev, info.st_ino)


def _host_tag() -> str:
    return hashlib.sha256(platform.node().encode()).hexdigest()[:8]


def _cache_candidates() -> list[tuple[Path, bool]]:
    """(directory, whether it may be named through a symbolic link), in :func:`cache_dirs` order."""
    dirs = []
    if os.environ.get("LAZYQ_KERNEL_CACHE"):
        dirs.append((Path(os.environ["LAZYQ_KERNEL_CACHE"]).expanduser(), True))
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"  # the XDG spec: relative is invalid
    dirs.append((base / "lazyq_torch", False))
    dirs.append((Path(tempfile.gettempdir()) / f"lazyq_torch_kernels_{max(_uid(), 0)}", False))
    return dirs


def cache_dirs() -> list[Path]:
    """Where libraries are looked for and built, in order: ``$LAZYQ_KERNEL_CACHE``, then
    ``$XDG_CACHE_HOME/lazyq_torch`` (``~/.cache/lazyq_torch`` without it), then
    ``<tmp>/lazyq_torch_kernels_<uid>``. A directory is used only when it is this user's and
    writable by nobody else, and only ``$LAZYQ_KERNEL_CACHE`` may be named through a symbolic
    link (:func:`compile_library`)."""
    return [directory for directory, _ in _cache_candidates()]


_private_dir: Optional[Path] = None


def _process_private_dir() -> Path:
    """A fresh directory of this process (``mkdtemp``: mode 0700), removed at exit: the last
    resort when no cache directory can be trusted."""
    global _private_dir
    if _private_dir is None or not _private_dir.is_dir():
        _private_dir = Path(tempfile.mkdtemp(prefix="lazyq_torch_kernels_"))
        atexit.register(shutil.rmtree, _private_dir, True)
    return _private_dir
