"""k-nearest-neighbour matchers (L1; L2 on the exact ones) behind one small interface
(docs/design.md §4, §7, §8).

Every matcher has ``add(keys (N, D))``, ``search(queries (B, D), k) -> (distances (B, k),
indices (B, k))``, ``ntotal`` (also ``len(matcher)``), ``dim``, ``reset()`` and
``state_dict()`` / ``load_state_dict()`` (tensors and JSON-able values only: see
:class:`Matcher`); the exact ones also ``remove(ids)`` (deletes and compacts the ids) and
``replace(ids, keys)`` (overwrites in place, ids kept: a capacity-bounded memory) and take
``metric="l1" | "l2"`` (the compiled kernel: L1 only). Distances are true distances (float32,
ascending; never squared), indices int64, the keys' rows; ``k > ntotal`` pads
with ``+inf`` / ``-1``. Equal distances, common in sensor data (every "nothing sensed"
situation is the zero vector), are broken uniformly at random per query from the matcher's
seeded generator (``tie_break="random"``), or to the lower index (``tie_break="index"``).

Backends:

* :class:`CdistMatcher`: ``torch.cdist(p=1)`` + ``topk`` by blocks, on any device, exact.
* :class:`KernelMatcher` (``"kernel"``): the compiled exact L1 kernel, CPU (``torch.cdist``
  where it does not build); the fastest exact backend on CPU.
* :class:`FaissFlatMatcher`: FAISS ``IndexFlat`` with ``METRIC_L1`` (or ``METRIC_L2``), CPU, exact.
* :class:`FaissIVFMatcher`: FAISS ``IndexIVFFlat`` with ``METRIC_L1``, CPU, approximate
  (exact when ``nprobe >= nlist``).
* :class:`KernelIVFMatcher` (``"kernel_ivf"``): an inverted file scanned by the compiled L1
  kernel, CPU, approximate (exact when ``nprobe >= nlist``); several times faster than
  ``faiss_ivf`` at the same recall on large memories.
* :class:`AutoMatcher` (``"auto"``): the kernel for CPU keys where it builds (else FAISS flat),
  cdist for accelerator keys.

Each matcher states its :attr:`~Matcher.capabilities` (:class:`MatcherCapabilities`: exact or
not, metric, engine, device, whether a consumer may compute its searches with another exact
engine, and whether it can remove and replace keys): the lazy policy chooses its path from them.
A new backend implements the hooks listed in :class:`Matcher`'s docstring and is checked by
:func:`lazyq_torch.testing.check_matcher`.

This package imports nothing from the simulator, the memory or the policies, so any learner
can reuse it.

Example:
    >>> import torch
    >>> from lazyq_torch.matchers import load_matcher, make_matcher
    >>> matcher = make_matcher("cdist", tie_break="index")
    >>> matcher.add(torch.zeros(3, 4))  # three identical "nothing sensed" situations
    >>> matcher.add(torch.ones(1, 4))
    >>> distances, indices = matcher.search(torch.zeros(1, 4), k=5)
    >>> distances.tolist(), indices.tolist()
    ([[0.0, 0.0, 0.0, 4.0, inf]], [[0, 1, 2, 3, -1]])

    A capacity-bounded memory overwrites its oldest slots in place (ids kept) and is saved as
    tensors and JSON-able values only:

    >>> matcher.replace([0], torch.full((1, 4), 2.0))  # slot 0 now holds (2, 2, 2, 2)
    >>> len(matcher), matcher.search(torch.full((1, 4), 2.0), k=1)[1].tolist()
    (4, [[0]])
    >>> twin = load_matcher(matcher.state_dict())
    >>> torch.equal(twin.search(torch.ones(2, 4), k=2)[1], matcher.search(torch.ones(2, 4), k=2)[1])
    True
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from lazyq_torch.matchers.auto import AutoMatcher
from lazyq_torch.matchers.base import Matcher, MatcherCapabilities
from lazyq_torch.matchers.state import STATE_FORMAT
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
        ValueError: unknown name; a constructor argument out of range (its name first, e.g.
            ``device`` when this torch cannot use it).
    """
    try:
        matcher_class = MATCHERS[name]
    except KeyError:
        raise ValueError(f"unknown matcher {name!r}; expected one of {sorted(MATCHERS)}") from None
    return matcher_class(**kwargs)


def load_matcher(state: Mapping[str, Any], **kwargs: Any) -> Matcher:
    """A new matcher of the class and configuration saved in ``state`` (a
    :meth:`Matcher.state_dict`), holding its keys and generator state.

    Args:
        state: the saved state (e.g. ``torch.load(path, weights_only=True)``).
        **kwargs: constructor arguments that do not change results (``n_threads``,
            ``max_block_bytes``, ``device``).

    Raises:
        ValueError: ``state`` is not a state of one of :data:`MATCHERS`, or
            :meth:`Matcher.load_state_dict` refuses it.
    """
    if not isinstance(state, Mapping) or state.get("format") != STATE_FORMAT:
        raise ValueError(f"state is not a matcher state (no format {STATE_FORMAT!r}): use Matcher.state_dict()")
    classes = {cls.__name__: cls for cls in MATCHERS.values()}
    cls = classes.get(state.get("class"))
    config = state.get("config")
    if cls is None:
        raise ValueError(
            f"state is a {state.get('class')!r} state; load_matcher builds {sorted(classes)} "
            "(build another class yourself, then call its load_state_dict)"
        )
    if not isinstance(config, Mapping):
        raise ValueError(f"state config must be a dict, got {type(config).__name__}")
    try:
        matcher = cls(**config, **kwargs)
    except TypeError as error:
        raise ValueError(f"state config {dict(config)} does not build a {cls.__name__}: {error}") from None
    matcher.load_state_dict(state)
    return matcher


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
    "load_matcher",
    "make_matcher",
]
