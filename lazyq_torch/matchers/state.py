"""Matcher states: what :meth:`Matcher.state_dict` saves and :meth:`Matcher.load_state_dict` checks
(docs/design.md §7.1)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from lazyq_torch.checks import all_finite

Matcher = Any
"""A :class:`~lazyq_torch.matchers.Matcher` (not imported: the base class imports this module)."""

STATE_FORMAT = "lazyq_torch.matcher"
"""The ``"format"`` entry of every :meth:`Matcher.state_dict`."""

STATE_VERSION = 1
"""The ``"version"`` entry of the states this module writes and reads."""

_STATE_ENTRIES = ("format", "version", "class", "config", "ntotal", "dim", "keys", "generator", "extra")


def state_error(message: str) -> ValueError:
    """The ``ValueError`` of a refused state (its message starts with ``state``)."""
    return ValueError(f"state {message}")


def check_centroids(matcher: Matcher, extra: dict[str, Tensor], keys: Tensor) -> None:
    """``ValueError`` unless ``extra`` is empty or holds IVF ``centroids`` (m, D) float32 finite, 1 <= m <= nlist."""
    unexpected = sorted(set(extra) - {"centroids"})
    if unexpected:
        raise ValueError(f"state extra has unexpected entries {unexpected} for a {type(matcher).__name__}")
    centroids = extra.get("centroids")
    if centroids is None:
        return
    if (
        centroids.dtype != torch.float32
        or centroids.shape[1:] != keys.shape[1:]
        or not 1 <= len(centroids) <= matcher.nlist
    ):
        raise ValueError(
            f"state extra centroids must be float32 of shape (m, {keys.shape[1]}) with 1 <= m <= "
            f"nlist={matcher.nlist}, got {centroids.dtype} {tuple(centroids.shape)}"
        )
    if not all_finite(centroids):
        raise ValueError("state extra centroids contain NaN or infinite values")


def state_of(matcher: Matcher) -> dict[str, Any]:
    """:meth:`Matcher.state_dict` of ``matcher``."""
    keys = matcher.stored_keys() if matcher._ntotal else None
    if keys is None:
        keys = torch.zeros((0, matcher._dim or 0), dtype=torch.float32)
    keys = keys.detach().to("cpu", torch.float32).contiguous().clone()
    return {
        "format": STATE_FORMAT,
        "version": STATE_VERSION,
        "class": type(matcher).__name__,
        "config": json.loads(json.dumps(matcher.state_config())),
        "ntotal": matcher._ntotal,
        "dim": matcher._dim,
        "keys": keys,
        "generator": matcher._generator.get_state(),
        "extra": {name: tensor.detach().cpu().clone() for name, tensor in matcher.extra_state().items()},
    }


def load_state(matcher: Matcher, state: Mapping[str, Any]) -> None:
    """:meth:`Matcher.load_state_dict`: every entry is checked before ``matcher`` changes."""
    if not isinstance(state, Mapping):
        raise state_error(f"must be a dict from Matcher.state_dict(), got {type(state).__name__}")
    if state.get("format") != STATE_FORMAT:
        raise state_error(f"is not a matcher state: format {state.get('format')!r}, expected {STATE_FORMAT!r}")
    if state.get("version") != STATE_VERSION:
        raise state_error(f"has version {state.get('version')!r}; this lazyq_torch reads version {STATE_VERSION}")
    missing = [name for name in _STATE_ENTRIES if name not in state]
    unexpected = sorted(str(name) for name in state if name not in _STATE_ENTRIES)
    if missing or unexpected:
        raise state_error(f"has missing entries {missing} / unexpected entries {unexpected}")
    if state["class"] != type(matcher).__name__:
        raise state_error(f"is a {state['class']!r} state, not a {type(matcher).__name__!r} one")
    config, ours = state["config"], json.loads(json.dumps(matcher.state_config()))
    if not isinstance(config, Mapping) or set(config) != set(ours):
        raise state_error(
            f"config must have the entries {sorted(ours)}, got "
            f"{sorted(config) if isinstance(config, Mapping) else type(config).__name__}"
        )
    for name in sorted(ours):
        if config[name] != ours[name]:
            raise state_error(
                f"config {name}={config[name]!r} differs from this matcher's {name}={ours[name]!r}: "
                f"build the matcher with {name}={config[name]!r} (or use load_matcher(state))"
            )
    ntotal, dim, keys = state["ntotal"], state["dim"], state["keys"]
    if isinstance(ntotal, bool) or not isinstance(ntotal, int) or ntotal < 0:
        raise state_error(f"ntotal must be an integer >= 0, got {ntotal!r}")
    if dim is not None and (isinstance(dim, bool) or not isinstance(dim, int) or dim < 1):
        raise state_error(f"dim must be None or an integer >= 1, got {dim!r}")
    expected = (ntotal, dim or 0)
    if (
        not isinstance(keys, Tensor)
        or keys.dtype != torch.float32
        or tuple(keys.shape) != expected
        or (dim is None and ntotal)
    ):
        raise state_error(
            f"keys must be a float32 tensor of shape (ntotal, dim) = {expected}, got "
            + (f"{keys.dtype} {tuple(keys.shape)}" if isinstance(keys, Tensor) else type(keys).__name__)
        )
    keys = keys.detach().to("cpu").contiguous()
    if not all_finite(keys):
        raise state_error("keys contain NaN or infinite values")
    generator_state = state["generator"]
    try:
        torch.Generator().set_state(generator_state)
    except (RuntimeError, TypeError, ValueError) as error:
        raise state_error(f"generator is not a torch CPU generator state ({error})") from None
    extra = state["extra"]
    if not isinstance(extra, Mapping) or not all(isinstance(t, Tensor) for t in extra.values()):
        raise state_error("extra must be a dict of tensors")
    matcher.check_extra_state(dict(extra), keys)
    matcher.reset()
    matcher._dim = None if dim is None else int(dim)
    matcher.load_keys(keys.clone(), {name: tensor.detach().cpu().contiguous() for name, tensor in extra.items()})
    matcher._ntotal = int(ntotal)
    matcher._generator.set_state(generator_state)
