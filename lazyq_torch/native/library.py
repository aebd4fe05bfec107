"""One package's compiled library, built on first use, and the switch that turns every kernel off
(docs/design.md §8).

Each package that has kernels keeps their C files in its own ``csrc`` folder and declares its
:class:`Library` (a name, the sources, the ctypes signatures). :meth:`Library.get` builds it on
the first call (:func:`lazyq_torch.native.compile_library`) and returns None where it does not
build, with ``LAZYQ_KERNELS=0`` in the environment or after :func:`set_enabled(False)
<set_enabled>`: the caller then uses its torch path.
"""

from __future__ import annotations

import ctypes
import os
import threading
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Optional

from lazyq_torch.native.build import PathLike, _warn_once, compile_library
from lazyq_torch.native.toolchain import NoCompilerError

CSRC = Path(__file__).resolve().parent.parent / "csrc"
"""The C headers every library includes (``lazyq_simd.h``)."""

_enabled = os.environ.get("LAZYQ_KERNELS", "1").strip().lower() not in ("0", "false", "no", "off")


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


ARGUMENT_TYPES = {"p": ctypes.c_void_p, "i": ctypes.c_int64, "u": ctypes.c_uint32, "f": ctypes.c_float}
"""The argument codes of a signature (:func:`declare`): a pointer (a tensor's data, or None),
``int64_t``, ``uint32_t``, ``float``."""


def declare(lib: ctypes.CDLL, signatures: Mapping[str, str]) -> None:
    """Set the ctypes signatures of ``lib``'s functions.

    Args:
        lib: a loaded library.
        signatures: ``{function name: argument codes}``, the codes of :data:`ARGUMENT_TYPES`
            separated by spaces, in the C order (e.g. ``"p i i p"`` for ``(const float*,
            int64_t, int64_t, float*)``). Every function returns an ``int64_t`` (its status or its
            count); ``lq_simd_path``, which every library built on ``lazyq_simd.h`` has, returns a
            string.
    """
    for name, codes in signatures.items():
        function = getattr(lib, name)
        function.argtypes = [ARGUMENT_TYPES[code] for code in codes.split()]
        function.restype = ctypes.c_int64
    if hasattr(lib, "lq_simd_path"):
        lib.lq_simd_path.restype = ctypes.c_char_p


class Library:
    """One package's compiled library: its C files, built on first use (:func:`compile_library`).

    Args:
        name: the library's file name in the cache (``<name>_<digest>.so``).
        sources: its ``.c`` files, compiled together into one shared object.
        signatures: the library's functions and their argument types (:func:`declare`).
        fallback: what the ``RuntimeWarning`` says when it does not build.
        include_dirs: header folders besides :data:`CSRC` (always on the include path).
    """

    def __init__(
        self,
        name: str,
        sources: Sequence[PathLike],
        *,
        signatures: Mapping[str, str],
        fallback: str,
        include_dirs: Sequence[PathLike] = (),
    ) -> None:
        self.name = name
        self.sources = [Path(source) for source in sources]
        self.include_dirs = [CSRC, *(Path(directory) for directory in include_dirs)]
        self.signatures = dict(signatures)
        self._loader = BuildOnce(self._build, fallback)

    def _build(self) -> ctypes.CDLL:
        lib = compile_library(self.sources, self.name, self.include_dirs)
        declare(lib, self.signatures)
        return lib

    def get(self) -> Optional[ctypes.CDLL]:
        """The loaded library, building it on the first call; None when disabled or unbuildable.

        A build failure is reported once as a ``RuntimeWarning`` and remembered (:attr:`failure`).
        """
        return self._loader.get() if _enabled else None

    def available(self) -> bool:
        """True when the kernels are enabled and this library built."""
        return self.get() is not None

    def failure(self) -> Optional[str]:
        """Why the library could not be built or loaded, or None."""
        return self._loader.failure

    def simd_path(self) -> Optional[str]:
        """The SIMD path the library was built with (``avx2``, ``vector`` or ``scalar``:
        ``csrc/lazyq_simd.h``), or None when it is unavailable."""
        lib = self.get()
        return None if lib is None else lib.lq_simd_path().decode()


def failure() -> Optional[str]:
    """Why a library could not be built or loaded (the first that failed), or None."""
    return next((loader.failure for loader in BuildOnce.instances if loader.failure), None)


def _after_fork_in_child() -> None:
    """A forked process: a fresh lock for every loader (another thread may have held the parent's)."""
    for loader in BuildOnce.instances:
        loader.after_fork()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)
