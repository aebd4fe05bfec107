"""A lazy-Q policy's stage choices as one object, :class:`LazyStages` (docs/design.md §4.3): the rule,
the per-entry values and the situation transform, each validating its own options."""

from __future__ import annotations

import dataclasses
from typing import Any, Optional, Union

from lazyq_torch.lazy.learned import LearnedEmbedding
from lazyq_torch.lazy.rule import LazyRule
from lazyq_torch.lazy.values import ValueSpec


@dataclasses.dataclass(frozen=True)
class TransformSpec:
    """What is applied to memory and queries alike before any matching (the defaults: nothing).

    Args:
        situation_dim: use only the first ``situation_dim`` components (16: the targets ring); None: all.
        ring_smoothing: sigma, in sectors, of a ring blur (:func:`~lazyq_torch.lazy.transforms.smooth_rings`); 0: none.
        n_sectors: sectors per ring of the blur (None: the memory's metadata, else 16).
        situation_transform: a :class:`~lazyq_torch.lazy.learned.LearnedEmbedding` (or a dict of its
            options) learned from the memory after ``situation_dim`` and the blur.
    """

    situation_dim: Optional[int] = None
    ring_smoothing: float = 0.0
    n_sectors: Optional[int] = None
    situation_transform: Optional[LearnedEmbedding] = None

    def __post_init__(self) -> None:
        for name in ("situation_dim", "n_sectors"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or int(value) != value or value < 1):
                raise ValueError(f"{name} must be null or an integer >= 1, got {value!r}")
        if isinstance(self.ring_smoothing, bool) or not (float(self.ring_smoothing) >= 0.0):
            raise ValueError(f"ring_smoothing must be >= 0 (sectors), got {self.ring_smoothing!r}")
        object.__setattr__(self, "ring_smoothing", float(self.ring_smoothing))
        learned = self.situation_transform
        if isinstance(learned, dict):
            object.__setattr__(self, "situation_transform", LearnedEmbedding(**learned))
        elif learned is not None and not isinstance(learned, LearnedEmbedding):
            raise TypeError(
                f"situation_transform must be a LearnedEmbedding, a dict of its options or None, "
                f"got {type(learned).__name__}"
            )


_PARTS = {"rule": LazyRule, "values": ValueSpec, "transform": TransformSpec}


@dataclasses.dataclass(frozen=True)
class LazyStages:
    """The stage choices of a lazy-Q policy: the rule, the values, the transform."""

    rule: LazyRule = dataclasses.field(default_factory=LazyRule)
    values: ValueSpec = dataclasses.field(default_factory=ValueSpec)
    transform: TransformSpec = dataclasses.field(default_factory=TransformSpec)

    @classmethod
    def from_options(cls, base: Union["LazyStages", None] = None, **options: Any) -> "LazyStages":
        """``base`` (default: the paper's stages) with the named options replaced, each in the
        part that owns it; an unknown name is a ``TypeError`` listing the known ones."""
        base = cls() if base is None else base
        owners = {field.name: part for part, kind in _PARTS.items() for field in dataclasses.fields(kind)}
        unknown = sorted(set(options) - set(owners))
        if unknown:
            raise TypeError(f"unknown lazy-Q option {unknown[0]!r} (the options: {', '.join(sorted(owners))})")
        parts = {}
        for part in _PARTS:
            mine = {name: value for name, value in options.items() if owners[name] == part}
            parts[part] = dataclasses.replace(getattr(base, part), **mine) if mine else getattr(base, part)
        return cls(**parts)

    def options(self) -> dict[str, Any]:
        """Every option by name (the inverse of :meth:`from_options`)."""
        return {
            field.name: getattr(getattr(self, part), field.name)
            for part, kind in _PARTS.items()
            for field in dataclasses.fields(kind)
        }


__all__ = ["LazyStages", "TransformSpec"]
