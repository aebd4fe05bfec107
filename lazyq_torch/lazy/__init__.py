"""The lazy-Q decision rule, its stages and backends (DESIGN.md section 4).

* :mod:`~lazyq_torch.lazy.rule`: the rule written once (:func:`~lazyq_torch.lazy.rule.decide`)
  and its stage choices (:class:`~lazyq_torch.lazy.rule.LazyRule`);
* :mod:`~lazyq_torch.lazy.candidates`, :mod:`~lazyq_torch.lazy.values`,
  :mod:`~lazyq_torch.lazy.transforms`: the stages other than the paper's defaults (an action
  grid, per-entry values such as counts or a Dyna Q, a ring blur of the situations);
* :mod:`~lazyq_torch.lazy.backends`: who computes the searches, chosen by the matchers'
  capabilities (torch on any device, or the compiled decision kernel on CPU,
  :mod:`~lazyq_torch.lazy.kernel`).

:class:`lazyq_torch.policies.LazyQPolicy` puts them together.
"""
