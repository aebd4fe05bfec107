"""Lazy Q-learning with the Pessimistic Algorithm, :class:`LazyQPolicy` (docs/design.md §4, §7.2;
paper sections 2 and 5): the rule of :mod:`lazyq_torch.lazy.rule`, its stages and a backend."""

from __future__ import annotations

import dataclasses
import warnings
from typing import Callable, Optional, Union

import torch

from lazyq_torch.checks import check_device
from lazyq_torch.lazy.backends import NEIGHBOUR_BOUND_MAX_ENTRIES, CompiledStages, TorchStages, delegates
from lazyq_torch.lazy.learned import FittedEmbedding, embed_memory
from lazyq_torch.lazy.stages import LazyStages
from lazyq_torch.lazy.transforms import ring_weights, smooth_rings
from lazyq_torch.lazy.values import coherent_set_size, entry_values
from lazyq_torch.matchers import Matcher, make_matcher
from lazyq_torch.memory import LazyMemory
from lazyq_torch.policies.base import Policy

MatcherSpec = Union[str, Callable[..., Matcher]]

BACKENDS = ("auto", "compiled", "torch")
"""The ``backend`` choices of :class:`LazyQPolicy`."""

__all__ = ["BACKENDS", "LazyQPolicy", "MatcherSpec", "NEIGHBOUR_BOUND_MAX_ENTRIES"]


class LazyQPolicy(Policy):
    """Lazy Q-learning over a frozen :class:`~lazyq_torch.memory.LazyMemory`.

    Args:
        memory: the lazy memory (N entries of dimension D).
        stages: the stage choices (:class:`~lazyq_torch.lazy.stages.LazyStages`); default the paper's.
        matcher: a matcher name (``cdist``, ``kernel``, ``faiss_flat``, ``faiss_ivf``, ``kernel_ivf``,
            ``auto``) or a factory returning a new empty :class:`~lazyq_torch.matchers.Matcher` (a
            Hydra ``_partial_`` node); two are built, over situations (N, D) and keys (N, D + 2).
        backend: ``"auto"`` (the compiled engine where the matchers and stages allow it, else the torch
            reference), ``"compiled"`` (refused where unsupported) or ``"torch"`` (docs/design.md §7.2).
        seed: seed of the matchers' tie-breaking generators (situations: seed, keys: seed + 1).
        **options: stage options by name, replacing those of ``stages``
            (:meth:`~lazyq_torch.lazy.stages.LazyStages.from_options`), the keys of
            ``conf/policy/lazy_*.yaml``: of the rule (:class:`~lazyq_torch.lazy.rule.LazyRule`:
            ``n_candidates``, ``set_size``, ``action_weight``, ``aggregator``, ``candidates``,
            ``grid_rotations``, ``grid_forwards``, ``order``, ``set_size_rule``,
            ``coherence_set_sizes``), of the values (:class:`~lazyq_torch.lazy.values.ValueSpec`:
            ``utility``, ``discount``, ``n_sweeps``, ``baseline``, ``baseline_size``) and of the
            transform (:class:`~lazyq_torch.lazy.stages.TransformSpec`: ``situation_dim``,
            ``ring_smoothing``, ``n_sectors``, ``situation_transform``).

    A K or k larger than N is clamped to N with a warning (the same decisions: padding never wins).
    ``act(situations (..., D)) -> actions (..., 2)``; ``decide(queries (B, D)) -> (actions (B, 2), bounds (B, K))``.
    """

    def __init__(
        self,
        memory: LazyMemory,
        stages: Optional[LazyStages] = None,
        *,
        matcher: MatcherSpec = "cdist",
        backend: str = "auto",
        seed: int = 0,
        **options,
    ) -> None:
        if not isinstance(memory, LazyMemory):
            raise TypeError(f"memory must be a LazyMemory, got {type(memory).__name__}")
        if len(memory) == 0:
            raise ValueError("memory is empty: a lazy policy needs at least one entry")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if stages is not None and not isinstance(stages, LazyStages):
            raise TypeError(f"stages must be a LazyStages, got {type(stages).__name__}")
        stages = LazyStages.from_options(stages, **options)
        rule, self.value_spec, transform = stages.rule, stages.values, stages.transform
        self.value_spec.check_memory(memory)
        self.n_sectors = None
        if transform.ring_smoothing > 0:
            self.n_sectors = int(transform.n_sectors or memory.n_sectors or 16)
            memory = memory._replace(
                situations=smooth_rings(memory.situations, transform.ring_smoothing, self.n_sectors),
                next_situations=smooth_rings(memory.next_situations, transform.ring_smoothing, self.n_sectors),
            )
        if transform.situation_dim is not None:
            if transform.situation_dim > memory.dim:
                raise ValueError(
                    f"situation_dim={transform.situation_dim} must be in [1, {memory.dim}] "
                    f"(the memory's situation dimension)"
                )
            memory = memory.select_dims(transform.situation_dim)
        learned = transform.situation_transform
        self.embedding: Optional[FittedEmbedding] = None if learned is None else learned.fit(memory, rule.action_weight)
        self._matched_memory = memory if self.embedding is None else embed_memory(memory, self.embedding)
        if rule.set_size_rule == "coherence":
            rule = dataclasses.replace(
                rule,
                set_size=coherent_set_size(self._matched_memory, rule.coherence_set_sizes, rule.action_weight, seed),
            )
        # More candidates or a larger similar set than the memory has entries only pads: clamp to N.
        for name in ("n_candidates", "set_size"):
            if getattr(rule, name) > len(memory) and (name == "set_size" or rule.candidates == "memory"):
                warnings.warn(
                    f"{name}={getattr(rule, name)} is larger than the memory (N={len(memory)} entries): "
                    f"using {name}={len(memory)} (the same decisions)",
                    stacklevel=2,
                )
                rule = dataclasses.replace(rule, **{name: len(memory)})
        self.rule, self.transform = rule, transform
        self.stages = LazyStages(rule, self.value_spec, transform)
        self.memory = memory
        self.situation_dim = transform.situation_dim
        self.seed = int(seed)
        self.backend_option = backend
        self._matcher_spec = matcher
        self._situation_matcher = self._make_matcher(0)
        self._key_matcher = self._make_matcher(1)
        if backend == "compiled" and not (delegates(self._situation_matcher) and delegates(self._key_matcher)):
            raise ValueError(
                "backend='compiled' needs exact L1 matchers that delegate their searches (cdist, kernel, auto)"
            )
        self.backend: Optional[Union[CompiledStages, TorchStages]] = None
        self._ring_weights: Optional[torch.Tensor] = None
        self._device: Optional[torch.device] = None

    n_candidates = property(lambda self: self.rule.n_candidates)
    set_size = property(lambda self: self.rule.set_size)
    aggregator = property(lambda self: self.rule.aggregator)

    def __repr__(self) -> str:
        defaults = LazyStages().options()
        changed = [
            f", {name}={value}"
            for name, value in self.stages.options().items()
            if name not in ("n_candidates", "set_size", "action_weight", "aggregator") and value != defaults[name]
        ]
        rule = self.rule
        return (
            f"LazyQPolicy(N={len(self.memory)}, D={self.memory.dim}, n_candidates={rule.n_candidates}, "
            f"set_size={rule.set_size}, action_weight={rule.action_weight}, aggregator={rule.aggregator.name}"
            + "".join(changed)
            + ")"
        )

    def _make_matcher(self, offset: int) -> Matcher:
        spec = self._matcher_spec
        if isinstance(spec, str):
            return make_matcher(spec, seed=self.seed + offset)
        if isinstance(spec, Matcher):
            raise TypeError("pass a matcher name or a factory (two matchers are built), not a Matcher instance")
        matcher = spec(seed=self.seed + offset)
        if not isinstance(matcher, Matcher):
            raise TypeError(f"matcher factory returned {type(matcher).__name__}, not a Matcher")
        return matcher

    def _prepare(self, device: torch.device) -> None:
        """Move the memory to the queries' device, choose the backend, compute the values (once per device)."""
        if self._device == device:
            return
        self.memory = self.memory.to(device)
        matched = self._matched_memory = self._matched_memory.to(device)
        matchers = (self._situation_matcher, self._key_matcher)
        why_not = CompiledStages.supports(self.rule, device, *matchers)
        if self.backend_option == "compiled" and why_not is not None:
            raise ValueError(f"backend='compiled' cannot run this configuration: {why_not}")
        if self.backend_option != "torch" and why_not is None:
            backend = CompiledStages(matched, self.rule, *matchers)
        else:
            backend = TorchStages(matched, self.rule, *matchers)
        backend.set_values(entry_values(matched, self.value_spec, self.rule, backend.sets, backend.situation_search))
        self.backend = backend
        if self.transform.ring_smoothing > 0:
            self._ring_weights = ring_weights(self.transform.ring_smoothing, self.n_sectors, device)
        self._device = device

    @property
    def path(self) -> Optional[str]:
        """Which backend computes the decisions (``"compiled"`` or ``"torch"``); None before the first."""
        return None if self.backend is None else self.backend.path

    @property
    def values(self) -> torch.Tensor:
        """(N,) the value of each memory entry that the similar sets gather (u, or Q after sweeps)."""
        self._prepare(self.memory.device)
        return self.backend.values

    def _queries(self, situations: torch.Tensor, name: str = "situations") -> torch.Tensor:
        """(B, D) float32 queries of the memory's dimension, checked, the backend ready for their device."""
        if not isinstance(situations, torch.Tensor):
            situations = torch.as_tensor(situations)
        check_device(situations, name)
        dim, width = self.memory.dim, situations.shape[-1] if situations.ndim else 0
        needed = dim if self.situation_dim is None else self.situation_dim
        if situations.ndim < 1 or width < needed or (self.situation_dim is None and width != dim):
            raise ValueError(
                f"{name} must have shape (..., {dim}) to match the memory's situation dimension "
                f"D={dim}, got {tuple(situations.shape)}"
            )
        queries = situations if situations.ndim == 2 else situations.reshape(-1, width)
        if width != dim:
            queries = queries[:, :dim]
        if queries.device != self._device:
            self._prepare(queries.device)
        return queries if queries.dtype == torch.float32 else queries.to(torch.float32)

    def _transform(self, queries: torch.Tensor) -> torch.Tensor:
        """The queries transformed as the memory was (the ring blur, then the learned embedding)."""
        if self.transform.ring_smoothing > 0:
            queries = smooth_rings(queries, self.transform.ring_smoothing, self.n_sectors, self._ring_weights)
        if self.embedding is not None:
            queries = self.embedding(queries)
        return queries

    def act(self, situations: torch.Tensor, sim=None) -> torch.Tensor:
        """Normalised actions (..., 2) of situations (..., D): what ``decide`` chooses."""
        if not isinstance(situations, torch.Tensor):
            situations = torch.as_tensor(situations)
        queries = self._transform(self._queries(situations))
        return self.backend.act(queries).view(*situations.shape[:-1], 2)

    @torch.no_grad()
    def decide(self, queries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The decision rule for queries (B, D): actions (B, 2) and the candidates' bounds (B, K)
        (``-inf`` for padding)."""
        if isinstance(queries, torch.Tensor):
            check_device(queries, "queries")
        queries = torch.as_tensor(queries)
        if queries.ndim != 2:
            raise ValueError(f"queries must have shape (B, D), got {tuple(queries.shape)}")
        queries = self._transform(self._queries(queries, "queries"))
        return self.backend.decide(queries)
