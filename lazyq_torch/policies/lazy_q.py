"""Lazy Q-learning with the Pessimistic Algorithm (docs/design.md §4; paper sections 2 and 5).

For B robots with situations s (B, D):

1. situation matcher: the K = ``n_candidates`` nearest memory entries to s by L1; candidate c
   proposes its stored action a_c;
2. similar sets: for each (robot, candidate), the k = ``set_size`` nearest entries to the key
   ``[s, w a_c]`` in the key space ``[s_i, w a_i]``; their values (utilities) (B, K, k);
3. aggregator: ``min`` over k (the pessimistic lower bound), or ``mean`` / ``max`` -> (B, K);
4. action comparator: the candidate with the greatest bound; ties go to the candidate nearest
   to s, and candidates at equal distance are in random order (the matcher breaks ties at random
   per query), so ties among those are random too.

No random action and no stored Q-value: bounds are computed when needed. The rule is written
once, as stages, in :mod:`lazyq_torch.lazy.rule`; every option of this policy (beyond the paper,
docs/beyond.md) is a choice of one stage, and one of two backends (:mod:`lazyq_torch.lazy.backends`)
computes it: the compiled CPU engine whenever the configuration is inside what it supports,
else the torch reference. ``act`` and ``decide`` give the same actions on both.
"""

from __future__ import annotations

import warnings
from typing import Callable, Optional, Sequence, Union

import torch

from lazyq_torch.aggregators import Aggregator
from lazyq_torch.checks import check_device
from lazyq_torch.lazy.backends import NEIGHBOUR_BOUND_MAX_ENTRIES, CompiledStages, TorchStages, delegates
from lazyq_torch.lazy.candidates import action_grid
from lazyq_torch.lazy.learned import FittedEmbedding, LearnedEmbedding, embed_memory
from lazyq_torch.lazy.rule import LazyRule
from lazyq_torch.lazy.transforms import ring_weights, smooth_rings
from lazyq_torch.lazy.values import SET_SIZE_RULES, ValueSpec, coherent_set_size, entry_values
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
        matcher: a matcher name (``cdist``, ``kernel``, ``faiss_flat``, ``faiss_ivf``,
            ``kernel_ivf``, ``auto``) or a factory returning a new empty
            :class:`~lazyq_torch.matchers.Matcher` (a Hydra ``_partial_`` node); two matchers are
            built, one over situations (N, D), one over keys (N, D + 2). Their
            :attr:`~lazyq_torch.matchers.Matcher.capabilities` select the backend: with exact L1
            matchers that delegate (cdist, kernel, auto) the compiled engine computes both
            searches on CPU; others (FAISS, IVF, a user's matcher) do the searches themselves.
        aggregator: ``"min"`` (Pessimistic Algorithm), ``"mean"``, ``"max"``, or an
            :class:`~lazyq_torch.aggregators.Aggregator`.
        n_candidates: K >= 1 (with ``candidates="grid"``, the grid's size is K and this is ignored);
            K > N is clamped to N with a warning (the same decisions: padding never wins).
        set_size: k >= 1 (k = 1 is plain nearest-neighbour lazy Q-learning; with
            ``set_size_rule="coherence"`` replaced by the chosen k); k > N is clamped to N with a warning.
        action_weight: w >= 0, weight of the action in the key space.
        situation_dim: use only the first ``situation_dim`` components of memory and queries
            (16 = the targets ring: the collective learner); None uses all.
        backend: ``"auto"`` (the compiled engine wherever it supports the configuration, else the
            torch reference), ``"compiled"`` (required: refused where unsupported) or ``"torch"``
            (the reference: the matchers' own searches and the torch stages).
        seed: seed of the matchers' tie-breaking generators (situations: seed, keys: seed + 1).

    Beyond the paper (docs/beyond.md; each option is one stage, the defaults are the paper's):
        utility: ``"sign"`` (the team reward) or ``"count"`` (the team count after the step).
        discount, n_sweeps: a Dyna-style Q over the memory's transitions (discount in [0, 1)).
        baseline, baseline_size: ``"situation"`` subtracts the mean value of the
            ``baseline_size`` entries nearest by situation (an advantage).
        candidates: ``"memory"`` or ``"grid"``; grid_rotations, grid_forwards: the grid
            (:func:`~lazyq_torch.lazy.candidates.action_grid`).
        secondary: the comparator's order among equal bounds, ``"nearest"`` or ``"mean"``.
        aggregation: ``"min"``, ``"mean"``, ``"max"`` or None; set, it takes precedence over
            ``aggregator`` (which the experiments inject from the job's ``aggregator`` group).
        set_size_rule: ``"fixed"`` or ``"coherence"``
            (:func:`~lazyq_torch.lazy.values.coherent_set_size` over ``coherence_set_sizes``).
        ring_smoothing: sigma in sectors of a ring blur of memory and queries before matching
            (:func:`~lazyq_torch.lazy.transforms.smooth_rings`; 0: raw situations); n_sectors:
            sectors per ring (None: the memory's metadata, else 16).
        situation_transform: a :class:`~lazyq_torch.lazy.learned.LearnedEmbedding`, a dict of its
            options, or None:
            an embedding learned from this policy's memory when it is set (after ``situation_dim``
            and the ring blur); memory and queries are matched in the embedding, the keys being
            ``[phi(s), w a]`` (:mod:`lazyq_torch.lazy.learned`).

    ``act(situations (..., D)) -> actions (..., 2)``: any leading shape, e.g. (E, R, D).
    ``decide(queries (B, D)) -> (actions (B, 2), bounds (B, K))``.
    """

    def __init__(
        self,
        memory: LazyMemory,
        matcher: MatcherSpec = "cdist",
        aggregator: Union[str, Aggregator] = "min",
        n_candidates: int = 10,
        set_size: int = 5,
        action_weight: float = 1.0,
        situation_dim: Optional[int] = None,
        backend: str = "auto",
        seed: int = 0,
        utility: str = "sign",
        discount: float = 0.0,
        n_sweeps: int = 0,
        candidates: str = "memory",
        grid_rotations: int = 9,
        grid_forwards: int = 3,
        secondary: str = "nearest",
        baseline: str = "none",
        baseline_size: int = 10,
        aggregation: Optional[str] = None,
        set_size_rule: str = "fixed",
        coherence_set_sizes: Sequence[int] = tuple(range(2, 11)),
        ring_smoothing: float = 0.0,
        n_sectors: Optional[int] = None,
        situation_transform: Optional[LearnedEmbedding] = None,
    ) -> None:
        if not isinstance(memory, LazyMemory):
            raise TypeError(f"memory must be a LazyMemory, got {type(memory).__name__}")
        if len(memory) == 0:
            raise ValueError("memory is empty: a lazy policy needs at least one entry")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if set_size_rule not in SET_SIZE_RULES:
            raise ValueError(f"set_size_rule must be one of {SET_SIZE_RULES}, got {set_size_rule!r}")
        self.value_spec = ValueSpec(utility=utility, discount=float(discount), n_sweeps=n_sweeps, baseline=baseline,
                                    baseline_size=baseline_size)
        self.value_spec.check_memory(memory)
        if aggregation is not None:
            aggregator = Aggregator(aggregation)
        aggregator = aggregator if isinstance(aggregator, Aggregator) else Aggregator(aggregator)
        if not (float(ring_smoothing) >= 0.0):
            raise ValueError(f"ring_smoothing must be >= 0 (sectors), got {ring_smoothing}")
        self.n_sectors = None
        if float(ring_smoothing) > 0:
            self.n_sectors = int(n_sectors or memory.n_sectors or 16)
            memory = memory._replace(
                situations=smooth_rings(memory.situations, float(ring_smoothing), self.n_sectors),
                next_situations=smooth_rings(memory.next_situations, float(ring_smoothing), self.n_sectors))
        if situation_dim is not None:
            if not (1 <= int(situation_dim) <= memory.dim):
                raise ValueError(
                    f"situation_dim={situation_dim} must be in [1, {memory.dim}] (the memory's situation dimension)"
                )
            memory = memory.select_dims(int(situation_dim))
        if isinstance(situation_transform, dict):  # its options, e.g. from JSON (examples/beyond_probe.py)
            situation_transform = LearnedEmbedding(**situation_transform)
        if situation_transform is not None and not isinstance(situation_transform, LearnedEmbedding):
            raise TypeError(f"situation_transform must be a LearnedEmbedding or None, "
                            f"got {type(situation_transform).__name__}")
        # Learned from the memory alone (its own tensors), once, when the memory is set.
        self.embedding: Optional[FittedEmbedding] = (
            None if situation_transform is None else situation_transform.fit(memory, float(action_weight)))
        self._matched_memory = memory if self.embedding is None else embed_memory(memory, self.embedding)
        self.set_size_rule = set_size_rule
        if set_size_rule == "coherence":
            set_size = coherent_set_size(self._matched_memory, coherence_set_sizes, action_weight, seed)
        # More candidates or a larger similar set than the memory has entries only pads (padded
        # entries never win), and a huge K or k made the searches take minutes: clamp to N.
        n_entries = len(memory)
        if candidates == "memory" and isinstance(n_candidates, int) and n_candidates > n_entries:
            warnings.warn(f"n_candidates={n_candidates} is larger than the memory (N={n_entries} entries): "
                          f"using n_candidates={n_entries} (the same decisions)", stacklevel=2)
            n_candidates = n_entries
        if isinstance(set_size, int) and set_size > n_entries:
            warnings.warn(f"set_size={set_size} is larger than the memory (N={n_entries} entries): "
                          f"using set_size={n_entries} (the same decisions)", stacklevel=2)
            set_size = n_entries
        grid = None
        if candidates == "grid":
            grid = action_grid(int(grid_rotations), int(grid_forwards))
        self.grid_rotations, self.grid_forwards = int(grid_rotations), int(grid_forwards)
        self.rule = LazyRule(n_candidates=n_candidates, set_size=set_size, action_weight=float(action_weight),
                             aggregator=aggregator, candidates=candidates, grid=grid, order=secondary,
                             ring_smoothing=float(ring_smoothing), n_sectors=self.n_sectors)
        self.memory = memory
        self.situation_dim = situation_dim
        self.seed = int(seed)
        self.backend_option = backend
        self._matcher_spec = matcher
        self._situation_matcher = self._make_matcher(0)
        self._key_matcher = self._make_matcher(1)
        if backend == "compiled" and not (delegates(self._situation_matcher) and delegates(self._key_matcher)):
            raise ValueError("backend='compiled' needs exact L1 matchers that delegate their searches "
                             "(cdist, kernel, auto)")
        self.backend: Optional[Union[CompiledStages, TorchStages]] = None
        self._ring_weights: Optional[torch.Tensor] = None
        self._device: Optional[torch.device] = None

    # ------------------------------------------------------------------ options, for reading
    n_candidates = property(lambda self: self.rule.n_candidates)
    set_size = property(lambda self: self.rule.set_size)
    action_weight = property(lambda self: self.rule.action_weight)
    aggregator = property(lambda self: self.rule.aggregator)
    candidates = property(lambda self: self.rule.candidates)
    secondary = property(lambda self: self.rule.order)
    ring_smoothing = property(lambda self: self.rule.ring_smoothing)
    utility = property(lambda self: self.value_spec.utility)
    discount = property(lambda self: self.value_spec.discount)
    n_sweeps = property(lambda self: self.value_spec.n_sweeps)
    baseline = property(lambda self: self.value_spec.baseline)
    baseline_size = property(lambda self: self.value_spec.baseline_size)

    def __repr__(self) -> str:
        options = []
        spec, rule = self.value_spec, self.rule
        for name, value, default in (("utility", spec.utility, "sign"), ("discount", spec.discount, 0.0),
                                     ("n_sweeps", spec.n_sweeps, 0), ("baseline", spec.baseline, "none"),
                                     ("candidates", rule.candidates, "memory"), ("secondary", rule.order, "nearest"),
                                     ("ring_smoothing", rule.ring_smoothing, 0.0),
                                     ("set_size_rule", self.set_size_rule, "fixed"),
                                     ("situation_transform", self.embedding, None)):
            if value != default:
                options.append(f", {name}={value}")
        return (
            f"LazyQPolicy(N={len(self.memory)}, D={self.memory.dim}, n_candidates={rule.n_candidates}, "
            f"set_size={rule.set_size}, action_weight={rule.action_weight}, aggregator={rule.aggregator.name}"
            + "".join(options) + ")"
        )

    # ------------------------------------------------------------------ set-up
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
        """Move the memory to the queries' device, choose the backend, compute the values (once
        per device)."""
        if self._device == device:
            return
        self.memory = self.memory.to(device)
        # what the matchers search: the memory, or its embedding (the same entries)
        matched = self._matched_memory = self._matched_memory.to(device)
        matchers = (self._situation_matcher, self._key_matcher)
        why_not = CompiledStages.supports(self.rule, device, *matchers)
        if self.backend_option == "compiled" and why_not is not None:
            raise ValueError(f"backend='compiled' cannot run this configuration: {why_not}")
        if self.backend_option != "torch" and why_not is None:
            backend = CompiledStages(matched, self.rule, *matchers)
        else:
            backend = TorchStages(matched, self.rule, *matchers)
        backend.set_values(entry_values(matched, self.value_spec, self.rule, backend.sets,
                                        backend.situation_search))
        self.backend = backend
        if self.rule.ring_smoothing > 0:
            self._ring_weights = ring_weights(self.rule.ring_smoothing, self.n_sectors, device)
        self._device = device

    @property
    def path(self) -> Optional[str]:
        """Which backend computes the decisions (``"compiled"`` or ``"torch"``); None before the
        first decision."""
        return None if self.backend is None else self.backend.path

    @property
    def values(self) -> torch.Tensor:
        """(N,) the value of each memory entry that the similar sets gather (u, or Q after sweeps)."""
        self._prepare(self.memory.device)
        return self.backend.values

    # ------------------------------------------------------------------ decision
    def _queries(self, situations: torch.Tensor, name: str = "situations") -> torch.Tensor:
        """Check: (B, D) float32 queries of the memory's dimension, the backend ready for their
        device."""
        if isinstance(situations, torch.Tensor):
            check_device(situations, name)
        situations = torch.as_tensor(situations)
        d_memory = self.memory.dim
        d_query = situations.shape[-1] if situations.ndim else 0
        needed = d_memory if self.situation_dim is None else int(self.situation_dim)
        if situations.ndim < 1 or (d_query != d_memory and self.situation_dim is None) or d_query < needed:
            raise ValueError(
                f"situations must have shape (..., {d_memory}) to match the memory's situation dimension "
                f"D={d_memory}, got {tuple(situations.shape)}"
            )
        queries = situations.reshape(-1, d_query)
        if d_query != d_memory:
            queries = queries[:, :d_memory]
        self._prepare(queries.device)
        return queries.to(torch.float32)

    def _transform(self, queries: torch.Tensor) -> torch.Tensor:
        """Transform: the queries as the memory was (the ring blur, then the learned embedding)."""
        if self.rule.ring_smoothing > 0:
            queries = smooth_rings(queries, self.rule.ring_smoothing, self.n_sectors, self._ring_weights)
        if self.embedding is not None:
            queries = self.embedding(queries)
        return queries

    def act(self, situations: torch.Tensor, sim=None) -> torch.Tensor:
        """Args: situations (..., D). Returns: actions (..., 2), normalised: what ``decide``
        chooses (check, transform, the backend's ``act``)."""
        situations = torch.as_tensor(situations)
        queries = self._transform(self._queries(situations))
        return self.backend.act(queries).view(*situations.shape[:-1], 2)

    @torch.no_grad()
    def decide(self, queries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The decision rule for a flat batch.

        Args:
            queries: (B, D) situations.

        Returns:
            actions (B, 2) and the bounds (B, K) of the candidates (``-inf`` for padding).
        """
        if isinstance(queries, torch.Tensor):
            check_device(queries, "queries")
        queries = torch.as_tensor(queries)
        if queries.ndim != 2:
            raise ValueError(f"queries must have shape (B, D), got {tuple(queries.shape)}")
        queries = self._transform(self._queries(queries, "queries"))
        return self.backend.decide(queries)
