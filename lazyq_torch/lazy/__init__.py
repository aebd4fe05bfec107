"""The lazy-Q decision rule, its stages and backends (docs/design.md §4, §7).

* :mod:`~lazyq_torch.lazy.rule`: the rule written once (:func:`~lazyq_torch.lazy.rule.decide`)
  and its choices (:class:`~lazyq_torch.lazy.rule.LazyRule`);
* :mod:`~lazyq_torch.lazy.stages`: a policy's stage choices as one object
  (:class:`~lazyq_torch.lazy.stages.LazyStages`: the rule, the values, the transform);
* :mod:`~lazyq_torch.lazy.candidates`, :mod:`~lazyq_torch.lazy.values`,
  :mod:`~lazyq_torch.lazy.transforms`, :mod:`~lazyq_torch.lazy.learned`: the stages other than
  the paper's defaults (an action grid, per-entry values such as counts or a Dyna Q, a ring blur
  of the situations, a learned embedding);
* :mod:`~lazyq_torch.lazy.backends`: the two computations of a decision, the torch reference
  (any device, any matcher) and the compiled CPU engine (:mod:`~lazyq_torch.lazy.kernel`), chosen
  by the matchers' capabilities.

:class:`lazyq_torch.policies.LazyQPolicy` puts them together.
"""

from lazyq_torch.lazy.rule import LazyRule
from lazyq_torch.lazy.stages import LazyStages, TransformSpec
from lazyq_torch.lazy.values import ValueSpec

__all__ = ["LazyRule", "LazyStages", "TransformSpec", "ValueSpec"]
