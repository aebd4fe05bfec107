"""The toolchain of the compiled kernels: which C compiler, and which flags (docs/design.md §8).

:func:`build_flags` is ``-O3 -march=native`` (plus ``-mno-avx512f`` on AVX-512 CPUs);
``$LAZYQ_MARCH`` replaces ``native``, ``$LAZYQ_CFLAGS`` adds flags. The compiler is ``$CC``,
else the first of ``cc``, ``gcc``, ``clang`` on ``$PATH``; where there is none,
:class:`NoCompilerError` says what that costs (:data:`NO_COMPILER`).
"""

from __future__ import annotations

import os
import platform
import shlex
import shutil
from typing import Optional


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


def _compiler() -> Optional[str]:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None
