"""L1 k-nearest-neighbour matchers behind one small interface (DESIGN §4, §7, §8).

Every matcher has ``add(keys (N, D))``, ``search(queries (B, D), k) -> (distances (B, k),
indices (B, k))``, ``ntotal``, ``dim`` and ``reset()``. Distances are true L1 distances
(float32, ascending; never squared), indices int64 in order of addition; ``k > ntotal`` pads
with ``+inf`` / ``-1``. Equal distances, common in sensor data (every "nothing sensed"
situation is the zero vector), are broken uniformly at random per query from the matcher's
seeded generator (``tie_break="random"``), or to the lower index (``tie_break="index"``).

Backends:

* :class:`CdistMatcher`: ``torch.cdist(p=1)`` + ``topk`` by blocks, on any device, exact.
* :class:`KernelMatcher` (``"kernel"``): the compiled exact L1 kernel, CPU (``torch.cdist``
  where it does not build); the fastest exact backend on CPU.
* :class:`FaissFlatMatcher`: FAISS ``IndexFlat`` with ``METRIC_L1``, CPU, exact.
* :class:`FaissIVFMatcher`: FAISS ``IndexIVFFlat`` with ``METRIC_L1``, CPU, approximate
  (exact when ``nprobe >= nlist``).
* :class:`KernelIVFMatcher` (``"kernel_ivf"``): an inverted file scanned by the compiled L1
  kernel, CPU, approximate (exact when ``nprobe >= nlist``); several times faster than
  ``faiss_ivf`` at the same recall on large memories.
* :class:`AutoMatcher` (``"auto"``): the kernel for CPU keys where it builds (else FAISS flat),
  cdist for accelerator keys.

Each matcher states its :attr:`~Matcher.capabilities` (:class:`MatcherCapabilities`: exact or
not, metric, engine, device, and whether a consumer may compute its searches with another exact
engine): the lazy policy chooses its path from them.

This package imports nothing from the simulator, the memory or the policies, so any learner
can reuse it.

Example:
    >>> import torch
    >>> from lazyq_torch.matchers import make_matcher
    >>> matcher = make_matcher("cdist", tie_break="index")
    >>> matcher.add(torch.zeros(3, 4))  # three identical "nothing sensed" situations
    >>> matcher.add(torch.ones(1, 4))
    >>> distances, indices = matcher.search(torch.zeros(1, 4), k=5)
    >>> distances.tolist(), indices.tolist()
    ([[0.0, 0.0, 0.0, 4.0, inf]], [[0, 1, 2, 3, -1]])
"""

from __future__ import annotations

from typing import Any

from lazyq_torch.matchers.auto import AutoMatcher
from lazyq_torch.matchers.base import Matcher, MatcherCapabilities
from lazyq_torch.matchers.cdist import CdistMatcher, KernelMatcher
from lazyq_torch.matchers.faiss_backends import FaissFlatMatcher, FaissIVFMatcher
from lazyq_torch.matchers.kernel_ivf import KernelIVFMatcher
from lazyq_torch.matchers.ties import TIE_BREAKS

MATCHERS: dict[str, type[Matcher]] = {
    "cdist": CdistMatcher,
    "kernel": KernelMatcher,
    "faiss_flat": FaissFlatMatcher,
    "faiss_ivf": FaissIVFMatcher,
    "kernel_ivf": KernelIVFMatcher,
    "auto": AutoMatcher,
}
"""Matcher classes by the name :func:`make_matcher` takes."""


def make_matcher(name: str, **kwargs: Any) -> Matcher:
    """Build a matcher by name.

    Args:
        name: one of ``"cdist"``, ``"kernel"``, ``"faiss_flat"``, ``"faiss_ivf"``, ``"kernel_ivf"``, ``"auto"``.
        **kwargs: the constructor arguments of that class (e.g. ``nlist``, ``nprobe``,
            ``tie_break``, ``seed``, ``device``).

    Returns:
        A new, empty matcher.

    Raises:
        ValueError: unknown name.
    """
    try:
        matcher_class = MATCHERS[name]
    except KeyError:
        raise ValueError(f"unknown matcher {name!r}; expected one of {sorted(MATCHERS)}") from None
    return matcher_class(**kwargs)


__all__ = [
    "MATCHERS",
    "TIE_BREAKS",
    "AutoMatcher",
    "CdistMatcher",
    "FaissFlatMatcher",
    "FaissIVFMatcher",
    "KernelIVFMatcher",
    "KernelMatcher",
    "Matcher",
    "MatcherCapabilities",
    "make_matcher",
]
