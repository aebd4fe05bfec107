"""k-nearest-neighbour matchers (L1, or L2 where one takes ``metric="l2"``) behind one interface (docs/design.md §7).

Every matcher has ``add``, ``search`` (true distances, ascending, ties broken per query; ``k > ntotal``
pads with ``+inf`` / ``-1``), ``ntotal``, ``dim``, ``reset`` and ``state_dict``; the exact ones also
``remove`` and ``replace``. The backends and how to write one: docs/design.md §7.1 and :class:`Matcher`.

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
    """A new, empty matcher of class ``MATCHERS[name]`` built with ``kwargs``.

    Raises:
        ValueError: unknown name; a constructor argument out of range (its name first).
    """
    if name not in MATCHERS:
        raise ValueError(f"unknown matcher {name!r}; expected one of {sorted(MATCHERS)}")
    return MATCHERS[name](**kwargs)


def load_matcher(state: Mapping[str, Any], **kwargs: Any) -> Matcher:
    """A new matcher of the class and config saved in ``state`` (a :meth:`Matcher.state_dict`), holding its keys.

    Args:
        **kwargs: constructor arguments that do not change results (``n_threads``, ``max_block_bytes``, ``device``).

    Raises:
        ValueError: ``state`` is not a state of one of :data:`MATCHERS`, or :meth:`Matcher.load_state_dict` refuses it.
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
