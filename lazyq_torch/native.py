"""The loader of the compiled CPU kernels: C files built at first use with the system compiler
(docs/design.md §8).

It imports nothing from the rest of the package. Each package that has kernels keeps their C
files in its own ``csrc`` folder and declares its :class:`Library`:

* :mod:`lazyq_torch.hashing`: the counter-based hash (``lazyq_torch/csrc/hash.c``);
* :mod:`lazyq_torch.matchers.kernels`: exact L1 k-nearest-neighbours, where the cost is the
  *selection*, not the arithmetic (``torch.topk`` on a (B, N) matrix costs more than computing
  it): distances block by block and a running top-width per query, so the (B, N) matrix never
  exists (``matchers/csrc/knn.c``); :mod:`lazyq_torch.matchers.kernel_ivf`: the inverted-file
  scan (``matchers/csrc/ivf.c``);
* :mod:`lazyq_torch.sim.cmommt`: the simulator's sensing and motion (``sim/csrc/cmommt.c``);
* :mod:`lazyq_torch.lazy.kernel`: the lazy-Q decision in one call (``lazy/csrc/decision.c``).

What they share (the vector type and its operations, the top-w heaps and sorted lists, the
32-bit mix) is ``lazyq_torch/csrc/lazyq_simd.h``, on every library's include path.

A library is compiled once per machine with ``cc -O3 -march=native`` (plus ``-mno-avx512f`` on
AVX-512 CPUs; ``$LAZYQ_MARCH`` replaces ``native``, ``$LAZYQ_CFLAGS`` adds flags: :func:`build_flags`)
into a cache directory
(``$LAZYQ_KERNEL_CACHE``, else ``$XDG_CACHE_HOME/lazyq_torch`` or ``~/.cache/lazyq_torch``, else
a private temporary directory: :func:`cache_dirs`), loaded only from a directory and a file of
this user's that nobody else may write, with :mod:`ctypes`, which releases the GIL during a
call, so large calls are split over ``torch.get_num_threads()`` Python threads
(:func:`run_parallel`). Nothing is built at import time; a library in the cache is used without
a compiler.

Where no compiler works, or with ``LAZYQ_KERNELS=0`` in the environment, or after
:func:`set_enabled(False) <set_enabled>`, every :meth:`Library.get` returns None and every
caller uses its torch path. The arithmetic is IEEE float32 in a fixed order (see
:mod:`lazyq_torch.matchers.kernels`) on every SIMD path the preprocessor picks (AVX2, GCC/clang
vector extensions, which become SSE2 on plain x86-64 and NEON on ARM, or scalar: ``lq_simd_path()``
in every library says which), so the kernels' results are the same bit for bit whatever the build
(``tests/test_portability.py``).
"""

from __future__ import annotations

import atexit
import concurrent.futures
import contextlib
import ctypes
import errno
import hashlib
import os
import platform
import secrets
import shlex
import shutil
import stat
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Optional, Union

import torch

CSRC = Path(__file__).resolve().parent / "csrc"
"""The C headers every library includes (``lazyq_simd.h``)."""

_lock = threading.Lock()
_enabled = os.environ.get("LAZYQ_KERNELS", "1").strip().lower() not in ("0", "false", "no", "off")
_pool: Optional[concurrent.futures.ThreadPoolExecutor] = None
_pool_size = 0

PathLike = Union[str, os.PathLike]


def set_enabled(enabled: bool) -> None:
    """Turn every compiled kernel on or off for this process (off: every caller uses torch)."""
    global _enabled
    _enabled = bool(enabled)


def enabled() -> bool:
    """Whether the kernels may be used (they may still fail to build: see :meth:`Library.get`)."""
    return _enabled


class BuildOnce:
    """A compiled library built on first use, once per process (thread-safe).

    Args:
        build: returns the loaded, declared library; any exception means "use torch".
        fallback: what the ``RuntimeWarning`` says when the build fails (once; the reason is
            kept in :attr:`failure`).
    """

    instances: list["BuildOnce"] = []
    """Every loader made (module-level singletons), for the after-fork reset and :func:`failure`."""

    def __init__(self, build: Callable[[], ctypes.CDLL], fallback: str) -> None:
        BuildOnce.instances.append(self)
        self._build, self._fallback = build, fallback
        self._lock = threading.Lock()
        self._tried = False
        self.library: Optional[ctypes.CDLL] = None
        self.failure: Optional[str] = None

    def get(self) -> Optional[ctypes.CDLL]:
        """The library, building it on the first call; None when it does not build."""
        if self._tried:
            return self.library
        with self._lock:
            if not self._tried:
                try:
                    self.library = self._build()
                except NoCompilerError as error:  # one warning for every library: what it costs, what to do
                    self.failure = str(error)
                    _warn_once("no compiler", str(error))
                except Exception as error:  # any failure means: use torch
                    self.failure = str(error)
                    warnings.warn(f"lazyq_torch: {self._fallback} ({error})", RuntimeWarning, stacklevel=3)
                self._tried = True
        return self.library

    def after_fork(self) -> None:
        """In a forked child: a fresh lock (another thread may have held the parent's)."""
        self._lock = threading.Lock()


class Library:
    """One package's compiled library: its C files, built on first use (:func:`compile_library`).

    Args:
        name: the library's file name in the cache (``<name>_<digest>.so``).
        sources: its ``.c`` files, compiled together into one shared object.
        declare: sets the ctypes signatures of the loaded library's functions.
        fallback: what the ``RuntimeWarning`` says when it does not build.
        include_dirs: header folders besides :data:`CSRC` (always on the include path).
    """

    def __init__(
        self,
        name: str,
        sources: Sequence[PathLike],
        *,
        declare: Callable[[ctypes.CDLL], None],
        fallback: str,
        include_dirs: Sequence[PathLike] = (),
    ) -> None:
        self.name = name
        self.sources = [Path(source) for source in sources]
        self.include_dirs = [CSRC, *(Path(directory) for directory in include_dirs)]
        self._declare = declare
        self._loader = BuildOnce(self._build, fallback)

    def _build(self) -> ctypes.CDLL:
        lib = compile_library(self.sources, self.name, self.include_dirs)
        self._declare(lib)
        return lib

    def get(self) -> Optional[ctypes.CDLL]:
        """The loaded library, building it on the first call; None when disabled or unbuildable.

        A build failure is reported once as a ``RuntimeWarning`` and remembered (:attr:`failure`).
        """
        return self._loader.get() if _enabled else None

    def available(self) -> bool:
        """True when the kernels are enabled and this library built."""
        return self.get() is not None

    @property
    def failure(self) -> Optional[str]:
        """Why the library could not be built or loaded, or None."""
        return self._loader.failure


def failure() -> Optional[str]:
    """Why a library could not be built or loaded (the first that failed), or None."""
    return next((loader.failure for loader in BuildOnce.instances if loader.failure), None)


def _cpu_signature() -> str:
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("flags") or line.startswith("Features"):
                    return line
    except OSError:
        pass
    return platform.processor()


def build_flags() -> list[str]:
    """The compiler flags of every library: ``-O3 -march=$LAZYQ_MARCH`` (default ``native``) and
    ``$LAZYQ_CFLAGS`` appended.

    ``native`` on a CPU with AVX-512 adds ``-mno-avx512f``: the kernels have no AVX-512 code
    (an AVX-512 path they had was measured slower on such a CPU than their AVX2 one), so the
    loader builds the AVX2 path there too, tuned for the CPU, and the compiler adds no AVX-512
    code of its own. ``LAZYQ_MARCH`` forces any other build: ``x86-64-v4`` (AVX-512 allowed),
    ``x86-64-v3`` (the AVX2 code of a CPU without AVX-512, to measure it on any x86-64 machine),
    ``x86-64`` (the SSE2 baseline); every setting is in the cache key, so each has its own
    libraries. The arithmetic does not depend on them (``-fno-fast-math -ffp-contract=off``):
    every setting gives the same results bit for bit.
    """
    march = os.environ.get("LAZYQ_MARCH", "").strip() or "native"
    avx512 = march == "native" and "avx512f" in _cpu_signature().split()
    return [
        *_FLAGS_BASE,
        f"-march={march}",
        *(["-mno-avx512f"] if avx512 else []),
        *shlex.split(os.environ.get("LAZYQ_CFLAGS", "")),
    ]


_FLAGS_BASE = ["-O3", "-std=gnu11", "-fPIC", "-shared", "-fno-fast-math", "-ffp-contract=off"]

NO_COMPILER = (
    "no C compiler found, so the compiled kernels are off and torch runs instead: exact kNN "
    "(matcher=kernel/auto), the lazy-Q decision and the simulator are 2-20x slower (the default "
    "job 2-3x, a Fig. 11 sweep 10-18x). Install gcc or clang (Debian/Ubuntu: apt install "
    "gcc; Fedora: dnf install gcc; macOS: xcode-select --install) or point CC at one; libraries "
    "already built in the cache are used without it. LAZYQ_KERNELS=0 turns the kernels off "
    "without this warning"
)


class NoCompilerError(RuntimeError):
    """No C compiler, and the library is not in the cache (:data:`NO_COMPILER` says what it costs)."""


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


def _process_alive(pid: int) -> bool:
    if os.name != "posix":  # os.kill(pid, 0) would send CTRL_C_EVENT on Windows: only the age counts
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (OverflowError, OSError):  # another user's live process (PermissionError), or unknowable
        return True
    return True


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
_warned: set[str] = set()


def _warn_once(key: str, message: str) -> None:
    if key not in _warned:
        _warned.add(key)
        warnings.warn(f"lazyq_torch: {message}", RuntimeWarning, stacklevel=4)


def _process_private_dir() -> Path:
    """A fresh directory of this process (``mkdtemp``: mode 0700), removed at exit: the last
    resort when no cache directory can be trusted."""
    global _private_dir
    if _private_dir is None or not _private_dir.is_dir():
        _private_dir = Path(tempfile.mkdtemp(prefix="lazyq_torch_kernels_"))
        atexit.register(shutil.rmtree, _private_dir, True)
    return _private_dir


def compile_library(sources: Sequence[PathLike], name: str, include_dirs: Sequence[PathLike] = ()) -> ctypes.CDLL:
    """Load ``<cache>/<name>_<digest>.so``, compiling the C files ``sources`` into it first when
    no cache directory has it.

    The digest covers the sources and the headers of ``include_dirs``, the flags
    (:func:`build_flags`), the CPU and the platform, not the compiler, so a library already
    built is used where no compiler exists. A library is loaded only from a directory and a
    file that belong to this user and that nobody else may write, checked on open descriptors
    and loaded through them (on Linux ``/proc/self/fd``; elsewhere only from a directory whose
    every ancestor is root's or this user's and, unless sticky, writable by nobody else), so a
    directory swapped between the check and the load is never used; the default directories
    are never reached through a symbolic link. Any other library (say one planted in a
    world-writable directory) is never loaded: a warning names it, and the library is built
    in the next trusted directory (:func:`cache_dirs`), or in a private temporary one. The
    build is atomic (:meth:`_CacheDir.build`), and what a killed build leaves is removed by the
    next. The files are compiled where they are, so the compiler's errors (kept in the
    exception) name the real file and line.

    Raises:
        NoCompilerError: the library is in no trusted cache directory and no compiler exists.
        RuntimeError: it does not compile, or no directory can hold it.
    """
    sources = [Path(source).resolve() for source in sources]
    include_dirs = [Path(directory).resolve() for directory in include_dirs]
    flags = build_flags()
    filename = f"{name}_{_digest(sources, include_dirs, flags)}.so"
    problems = []
    for directory, follow in _cache_candidates():  # first: is it built already?
        try:
            with _CacheDir.open(directory, create=False, follow=follow) as cache:
                try:
                    lib = cache.load(filename)
                except _Untrusted as problem:
                    problems.append(f"{cache.path / filename}: {problem}")
                    _warn_once(
                        str(cache.path / filename),
                        f"not loading {cache.path / filename}: {problem}; building it elsewhere",
                    )
                    continue
                if lib is not None:
                    return lib
        except FileNotFoundError:
            continue
        except (_Untrusted, OSError) as problem:
            problems.append(f"{directory}: {problem}")
            _warn_once(str(directory), f"not using the kernel cache {directory}: {problem}")
    compiler = _compiler()
    if compiler is None:
        raise NoCompilerError(NO_COMPILER)
    command = [compiler, *flags, *(f"-I{directory}" for directory in include_dirs), *map(str, sources), "-lm"]
    candidates = [*_cache_candidates(), (None, False)]
    for directory, follow in candidates:  # then: build it in the first trusted directory
        try:
            private = directory is None
            with _CacheDir.open(_process_private_dir() if private else directory, create=True, follow=follow) as cache:
                if cache.has(filename):  # built meanwhile by another process, or not to be trusted
                    lib = cache.load(filename)
                    if lib is not None:
                        return lib
                return cache.build(filename, command)
        except (_Untrusted, OSError, subprocess.SubprocessError) as error:
            problems.append(f"{directory}: {error}")
    raise RuntimeError("no kernel cache directory could hold the library: " + "; ".join(problems))


def _compiler() -> Optional[str]:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _digest(sources: Sequence[Path], include_dirs: Sequence[Path], flags: Sequence[str]) -> str:
    """Over every source and header (each include folder's ``.h`` files), by name and content, the
    flags, the CPU and the platform (not the compiler: a built library needs none)."""
    headers = sorted({header for directory in include_dirs for header in Path(directory).glob("*.h")})
    parts = []
    for path in [*sources, *headers]:
        parts += [path.name, path.read_text()]
    parts += [" ".join(flags), _cpu_signature(), platform.machine(), sys.platform]
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:16]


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
    for loader in BuildOnce.instances:
        loader.after_fork()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def check(status: int, name: str) -> None:
    """Raise ``MemoryError`` unless a kernel's status is 0 (its work buffers did not allocate)."""
    if status != 0:
        raise MemoryError(f"lazyq_torch kernel {name} could not allocate its work buffers")


__all__: Sequence[str] = [
    "CSRC",
    "NO_COMPILER",
    "BuildOnce",
    "Library",
    "NoCompilerError",
    "build_flags",
    "cache_dirs",
    "check",
    "compile_library",
    "enabled",
    "failure",
    "n_threads",
    "pointer",
    "run_parallel",
    "set_enabled",
    "torch_threads",
]
