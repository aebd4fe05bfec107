"""Compiling a library into the kernel cache, or finding it there: :func:`compile_library`
(docs/design.md §8).

A library's file name is ``<name>_<digest>.so``, the digest over its sources and headers, the
flags, the CPU and the platform (not the compiler: a library already built is used without one).
It is looked for in every trusted cache directory first (:mod:`lazyq_torch.native.cache`), then
built in the first that can hold it.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import subprocess
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Union

from lazyq_torch.native.cache import _cache_candidates, _CacheDir, _process_private_dir, _Untrusted
from lazyq_torch.native.toolchain import NO_COMPILER, NoCompilerError, _compiler, _cpu_signature, build_flags

PathLike = Union[str, os.PathLike]

_warned: set[str] = set()


def _warn_once(key: str, message: str) -> None:
    if key not in _warned:
        _warned.add(key)
        warnings.warn(f"lazyq_torch: {message}", RuntimeWarning, stacklevel=4)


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


def _digest(sources: Sequence[Path], include_dirs: Sequence[Path], flags: Sequence[str]) -> str:
    """Over every source and header (each include folder's ``.h`` files), by name and content, the
    flags, the CPU and the platform (not the compiler: a built library needs none)."""
    headers = sorted({header for directory in include_dirs for header in Path(directory).glob("*.h")})
    parts = []
    for path in [*sources, *headers]:
        parts += [path.name, path.read_text()]
    parts += [" ".join(flags), _cpu_signature(), platform.machine(), sys.platform]
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:16]
