"""The lazy-Q decision rule (:mod:`~lazyq_torch.lazy.rule`), its stages and its backends
(docs/design.md §4, §7); :class:`lazyq_torch.policies.LazyQPolicy` puts them together."""

from lazyq_torch.lazy.rule import LazyRule
from lazyq_torch.lazy.stages import LazyStages, TransformSpec
from lazyq_torch.lazy.values import ValueSpec

__all__ = ["LazyRule", "LazyStages", "TransformSpec", "ValueSpec"]
