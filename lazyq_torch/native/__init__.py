"""The loader of the compiled CPU kernels: C files built at first use with the system compiler
(docs/design.md §8).

It imports nothing from the rest of the package but :mod:`lazyq_torch.files` (the ground floor).
Each package that has kernels keeps their C files in its own ``csrc`` folder and declares its
:class:`Library`:

* :mod:`lazyq_torch.hashing`: the counter-based hash (``lazyq_torch/csrc/hash.c``);
* :mod:`lazyq_torch.matchers.kernels`: exact L1 k-nearest-neighbours, where the cost is the
  *selection*, not the arithmetic (``torch.topk`` on a (B, N) matrix costs more than computing
  it): distances block by block and a running top-width per query, so the (B, N) matrix never
  exists (``matchers/csrc/knn.c``); :mod:`lazyq_torch.matchers.kernel_ivf`: the inverted-file
  scan (``matchers/csrc/ivf.c``);
* :mod:`lazyq_torch.sim.kernels`: the simulator's sensing and motion (``sim/csrc/cmommt.c``);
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

One module a concern, each name re-exported here (``native.Library``, ``native.run_parallel``):

* :mod:`~lazyq_torch.native.library`: :class:`Library`, :class:`BuildOnce`, the on/off switch;
* :mod:`~lazyq_torch.native.build`: :func:`compile_library`, the cache key, the build;
* :mod:`~lazyq_torch.native.cache`: the cache directories and what makes one trusted;
* :mod:`~lazyq_torch.native.toolchain`: the compiler and :func:`build_flags`;
* :mod:`~lazyq_torch.native.calls`: :func:`pointer`, :func:`check`, :func:`run_parallel`,
  :func:`n_threads`, :func:`torch_threads`.

A test that patches an internal patches it where it is looked up: ``native.build._compiler``,
``native.cache._FD_PATHS``, not the name re-exported here.
"""

from collections.abc import Sequence

from lazyq_torch.native.build import compile_library
from lazyq_torch.native.cache import cache_dirs
from lazyq_torch.native.calls import check, n_threads, pointer, run_parallel, torch_threads
from lazyq_torch.native.library import ARGUMENT_TYPES, CSRC, BuildOnce, Library, declare, enabled, failure, set_enabled
from lazyq_torch.native.toolchain import NO_COMPILER, NoCompilerError, build_flags

# Internals the tests call (read, not patch: see above).
from lazyq_torch.native.build import _digest as _digest
from lazyq_torch.native.cache import _BUILD_MARK as _BUILD_MARK, _CacheDir as _CacheDir, _host_tag as _host_tag
from lazyq_torch.native.toolchain import _compiler as _compiler

__all__: Sequence[str] = [
    "ARGUMENT_TYPES",
    "CSRC",
    "NO_COMPILER",
    "BuildOnce",
    "Library",
    "NoCompilerError",
    "build_flags",
    "cache_dirs",
    "check",
    "compile_library",
    "declare",
    "enabled",
    "failure",
    "n_threads",
    "pointer",
    "run_parallel",
    "set_enabled",
    "torch_threads",
]
