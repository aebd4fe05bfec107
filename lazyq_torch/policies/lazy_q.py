"""Lazy Q-learning with the Pessimistic Algorithm (DESIGN.md section 4; paper sections 2 and 5).

For B robots with situations s (B, D):

1. situation matcher: the K = ``n_candidates`` nearest memory entries to s by L1; candidate c
   proposes its stored action a_c;
2. similar sets: for each (robot, candidate), the k = ``set_size`` nearest entries to the key
   ``[s, w a_c]`` in the key space ``[s_i, w a_i]``; their utilities (B, K, k);
3. aggregator: ``min`` over k (the pessimistic lower bound), or ``mean`` / ``max`` -> (B, K);
4. action comparator: the candidate with the greatest bound; ties go to the candidate nearest
   to s, and candidates at equal distance are in random order (the matcher breaks ties at random
   per query), so ties among those are random too.

No random action and no stored Q-value: bounds are computed when needed.
"""

from __future__ import annotations

from typing import Callable, Optional, Union

import torch

from lazyq_torch.aggregators import Aggregator, masked_max, masked_mean, masked_min
from lazyq_torch.lazy.kernel import LazyKernel
from lazyq_torch.matchers import CdistMatcher, Matcher, kernels, make_matcher
from lazyq_torch.matchers.base import all_finite, as_matrix
from lazyq_torch.matchers.cdist import torch_threads
from lazyq_torch.matchers.ties import draw_tie_seeds, search_with_ties
from lazyq_torch.memory import LazyMemory
from lazyq_torch.policies.base import Policy

MatcherSpec = Union[str, Callable[..., Matcher]]

NEIGHBOUR_BOUND_MAX_ENTRIES = 20_000
"""Largest memory whose entries' k nearest keys the compiled path computes once (an N x N
search, ~1 s at this size on one core): they bound the similar-set scans. Larger memories scan
without the bound (same results)."""


class LazyQPolicy(Policy):
    """Lazy Q-learning over a frozen :class:`~lazyq_torch.memory.LazyMemory`.

    Args:
        memory: the lazy memory (N entries of dimension D).
        matcher: a matcher name (``cdist``, ``faiss_flat``, ``faiss_ivf``, ``auto``) or a
            factory returning a new empty :class:`~lazyq_torch.matchers.Matcher` (a Hydra
            ``_partial_`` node); two matchers are built, one over situations (N, D), one over
            keys (N, D + 2).
        aggregator: ``"min"`` (Pessimistic Algorithm), ``"mean"``, ``"max"``, or an
            :class:`~lazyq_torch.aggregators.Aggregator`.
        n_candidates: K >= 1.
        set_size: k >= 1 (k = 1 is plain nearest-neighbour lazy Q-learning).
        action_weight: w >= 0, weight of the action in the key space.
        situation_dim: use only the first ``situation_dim`` components of memory and queries
            (16 = the targets ring: the collective learner); None uses all.
        fused: compute the similar-set search with the factorised distance
            ``|s - s_i|_1 + w |a_c - a_i|_1`` (the situation part shared by the K candidates of
            a robot). Only with the cdist matcher; ``"auto"`` uses it whenever that is the
            matcher. Results equal the generic path up to float rounding of the distance sums.
            On CPU, where the compiled kernels build (:mod:`lazyq_torch.matchers.kernels`), the
            whole decision is one call (:class:`~lazyq_torch.matchers.kernels.LazyKernel`): both
            searches with the matchers' tie rules and one seed draw from each matcher's
            generator, the built-in aggregations and the comparator, equal bit for bit to the
            generic path over kernel matchers (key distances summed exactly as a plain L1 search
            over ``[s, w a_c]``; the situation part computed once per distinct situation).
            ``act`` then goes from the situations to the actions in that one call
            (:meth:`~lazyq_torch.matchers.kernels.LazyKernel.choose`, which also checks them for
            NaN / inf): the same actions and seed draws as ``decide``, without the bounds.
        seed: seed of the matchers' tie-breaking generators.

    ``act(situations (..., D)) -> actions (..., 2)``: any leading shape, e.g. (E, R, D).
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
        fused: Union[bool, str] = "auto",
        seed: int = 0,
    ) -> None:
        if not isinstance(memory, LazyMemory):
            raise TypeError(f"memory must be a LazyMemory, got {type(memory).__name__}")
        if len(memory) == 0:
            raise ValueError("memory is empty: a lazy policy needs at least one entry")
        for name, value in (("n_candidates", n_candidates), ("set_size", set_size)):
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if not (action_weight >= 0):
            raise ValueError(f"action_weight must be >= 0, got {action_weight}")
        if situation_dim is not None:
            if not (1 <= int(situation_dim) <= memory.dim):
                raise ValueError(
                    f"situation_dim={situation_dim} must be in [1, {memory.dim}] (the memory's situation dimension)"
                )
            memory = memory.select_dims(int(situation_dim))
        self.memory = memory
        self.n_candidates, self.set_size = int(n_candidates), int(set_size)
        self.action_weight = float(action_weight)
        self.situation_dim = situation_dim
        self.aggregator = aggregator if isinstance(aggregator, Aggregator) else Aggregator(aggregator)
        self.seed = int(seed)
        self._matcher_spec = matcher
        self._situation_matcher = self._make_matcher(0)
        self._key_matcher = self._make_matcher(1)
        if fused not in (True, False, "auto"):
            raise ValueError(f"fused must be true, false or 'auto', got {fused!r}")
        self.fused = isinstance(self._key_matcher, CdistMatcher) if fused == "auto" else bool(fused)
        if self.fused and not isinstance(self._key_matcher, CdistMatcher):
            raise ValueError("fused=True needs the cdist matcher")
        self._device: Optional[torch.device] = None

    def __repr__(self) -> str:
        return (
            f"LazyQPolicy(N={len(self.memory)}, D={self.memory.dim}, n_candidates={self.n_candidates}, "
            f"set_size={self.set_size}, action_weight={self.action_weight}, aggregator={self.aggregator.name})"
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
        """Move the memory to the queries' device and fill the matchers (once per device).

        On CPU, when the fused path is on and the compiled kernels build, also pack the
        memory for them (:mod:`lazyq_torch.matchers.kernels`): both searches then run there.
        """
        if self._device == device:
            return
        self.memory = self.memory.to(device)
        self._situation_matcher.reset()
        self._key_matcher.reset()
        self._situation_matcher.add(self.memory.situations)
        self._key_matcher.add(self.memory.keys(self.action_weight))
        self._utilities = self.memory.utilities.to(torch.float32)
        self._weighted_actions = self.action_weight * self.memory.actions
        situation_matcher = self._situation_matcher
        self._kernel = (
            self.fused
            and device.type == "cpu"
            and isinstance(situation_matcher, CdistMatcher)
            and situation_matcher.p == 1.0
            and kernels.available()
            and self.n_candidates < kernels.HEAP_MAX_WIDTH
            and self.set_size < kernels.HEAP_MAX_WIDTH
        )
        if self._kernel:
            neighbours = None
            if len(self.memory) <= NEIGHBOUR_BOUND_MAX_ENTRIES:
                # Each entry's k nearest keys: they bound the k-th distance of a robot's key with
                # that entry's action, so the similar-set scans skip most entries (exact results).
                keys = self.memory.keys(self.action_weight)
                neighbours = kernels.l1_topk(keys, kernels.pack(keys), len(self.memory), self.set_size)[1]
            self._lazy_kernel = LazyKernel(self.memory.situations, self._weighted_actions, self._utilities,
                                           neighbours)
            # The built-in reductions run in the kernel too (same values); a custom one in torch.
            name = self.aggregator.name
            builtin = self.aggregator.reduction is {"min": masked_min, "mean": masked_mean, "max": masked_max}.get(name)
            self._kernel_aggregation = name if builtin else None
        self._device = device

    # ------------------------------------------------------------------ decision
    def act(self, situations: torch.Tensor, sim=None) -> torch.Tensor:
        """Args: situations (..., D). Returns: actions (..., 2), normalised."""
        situations = torch.as_tensor(situations)
        d_memory = self.memory.dim
        d_query = situations.shape[-1] if situations.ndim else 0
        needed = d_memory if self.situation_dim is None else int(self.situation_dim)
        if situations.ndim < 1 or (d_query != d_memory and self.situation_dim is None) or d_query < needed:
            raise ValueError(
                f"situations must have shape (..., {d_memory}) to match the memory's situation dimension "
                f"D={d_memory}, got {tuple(situations.shape)}"
            )
        lead = situations.shape[:-1]
        queries = situations.reshape(-1, d_query)[:, :d_memory].to(torch.float32)
        self._prepare(queries.device)
        if self._choose_in_kernel(queries.shape[0]):
            # The per-step path: the decision in one compiled call that also checks finiteness and
            # gathers the chosen actions (what decide() returns, without the bounds).
            queries = queries.contiguous()
            rules = self._tie_rules()
            try:
                chosen = self._lazy_kernel.choose(queries, self.n_candidates, self.set_size, candidate_rule=rules[0],
                                                  key_rule=rules[1], aggregation=self._kernel_aggregation,
                                                  action_table=self.memory.actions)
            except ValueError:
                if not all_finite(queries):
                    raise ValueError("situations must be finite (got NaN or inf)") from None
                raise
            return chosen.view(*lead, 2)
        if not all_finite(situations):
            raise ValueError("situations must be finite (got NaN or inf)")
        actions, _ = self.decide(queries)
        return actions.reshape(*lead, 2)

    def _tie_rules(self) -> list[tuple[str, tuple[int, int]]]:
        """Each matcher's tie rule and the seeds of this call (one draw from its generator)."""
        rules = []
        for matcher in (self._situation_matcher, self._key_matcher):
            seeds = draw_tie_seeds(matcher.generator) if matcher.tie_break == "random" else (0, 0)
            rules.append((matcher.tie_break, seeds))
        return rules

    def _choose_in_kernel(self, n_queries: int) -> bool:
        """Whether act() can take the one-call decision: the kernel path with a built-in
        aggregation, float32 actions, and a batch the kernel would run in one part."""
        actions = self.memory.actions
        if not (self._kernel and self._kernel_aggregation is not None and actions.dtype == torch.float32
                and actions.is_contiguous()):
            return False
        n_threads = getattr(self._situation_matcher, "n_threads", None) or torch.get_num_threads()
        return self._lazy_kernel.parts(n_queries, self.n_candidates, int(n_threads)) == 1

    @torch.no_grad()
    def decide(self, queries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The decision rule for a flat batch.

        Args:
            queries: (B, D) situations.

        Returns:
            actions (B, 2) and the lower bounds (B, K) of the candidates (``-inf`` for padding).
        """
        self._prepare(queries.device)
        if self._kernel:
            # The kernels split large calls over the threads themselves; the many small torch ops
            # of the tie-breaking run faster on one (DESIGN §8: two threads stall when another
            # process holds a core).
            self._outer_threads = torch.get_num_threads()
            with torch_threads(1 if self._outer_threads > 1 else None):
                return self._decide(queries)
        return self._decide(queries)

    def _decide(self, queries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, K, k = queries.shape[0], self.n_candidates, self.set_size
        if self._kernel:
            candidates, similar, bounds, best = self._sets_kernel(queries)
            if bounds is not None:
                chosen = self.memory.actions[candidates.gather(1, best[:, None]).squeeze(1).clamp_min(0)]
                return chosen, bounds
            candidate_actions = self.memory.actions[candidates.clamp_min(0)]  # (B, K, 2)
        else:
            _, candidates = self._situation_matcher.search(queries, K)  # (B, K), nearest first
            candidate_actions = self.memory.actions[candidates.clamp_min(0)]  # (B, K, 2)
            if self.fused:
                similar = self._similar_sets_fused(queries, candidate_actions, k)
            else:
                keys = torch.cat((queries[:, None, :].expand(B, K, -1), self.action_weight * candidate_actions),
                                 dim=-1)
                _, similar = self._key_matcher.search(keys.reshape(B * K, -1), k)
                similar = similar.reshape(B, K, k)
        valid_candidate = candidates >= 0
        valid = similar >= 0
        utilities = self._utilities[similar.clamp_min(0)]  # (B, K, k)
        bounds = self.aggregator(utilities, valid)
        bounds = torch.where(valid_candidate, bounds, torch.full_like(bounds, float("-inf")))
        # argmax returns the first maximum: candidates are ordered nearest first (random among
        # equal distances), so ties go to the nearest candidate.
        best = bounds.argmax(dim=1)
        chosen = candidate_actions[torch.arange(B, device=queries.device), best]
        return chosen, bounds

    def _kernel_threads(self, matcher: Matcher) -> int:
        """Threads of one kernel call: the matcher's setting, else the caller's torch setting."""
        n_threads = getattr(matcher, "n_threads", None)
        return int(n_threads) if n_threads else getattr(self, "_outer_threads", 1)

    def _sets_kernel(self, queries: torch.Tensor):
        """Candidates (B, K) and similar sets (B, K, k) in one compiled call
        (:meth:`lazyq_torch.matchers.kernels.LazyKernel.search`): what
        ``self._situation_matcher.search`` then ``self._key_matcher.search`` of the keys
        ``[s, w a_c]`` return, bit for bit, with the matchers' tie rules, one seed draw from each
        matcher's generator, and validation; with a built-in aggregator also the bounds (B, K)
        and the chosen candidate (B,) (else None, None).

        Robots with identical situations (all the "nothing sensed" ones) share their raw
        searches, and so do their common (situation, candidate) keys; each still gets its own
        random tie-breaks.
        """
        situation_matcher = self._situation_matcher
        queries = as_matrix(queries, "queries", "B", situation_matcher.dim)
        rules = self._tie_rules()
        n_threads = getattr(situation_matcher, "n_threads", None) or getattr(self, "_outer_threads", 1)
        return self._lazy_kernel.search(queries, self.n_candidates, self.set_size, candidate_rule=rules[0],
                                        key_rule=rules[1], aggregation=self._kernel_aggregation,
                                        n_threads=int(n_threads))

    def _similar_sets_fused(self, queries: torch.Tensor, candidate_actions: torch.Tensor, k: int) -> torch.Tensor:
        """Similar sets by the factorised key distance, with the matchers' tie rules.

        ``|[s, w a_c] - [s_i, w a_i]|_1 = |s - s_i|_1 + w |a_c - a_i|_1``: the situation part is
        computed once per robot and broadcast over its K candidates.
        """
        B, K, _ = candidate_actions.shape
        memory_situations = self.memory.situations
        weighted = self._weighted_actions
        N = memory_situations.shape[0]
        flat = torch.cat((queries[:, None, :].expand(B, K, -1), self.action_weight * candidate_actions), dim=-1)
        flat = flat.reshape(B * K, -1)
        d = queries.shape[1]
        # Rows per block so that a block's (rows, K, N) distances stay under ~64 MB.
        rows_per_block = max(1, (64 * 2**20) // (4 * K * N))

        def distances_of(rows: torch.Tensor) -> torch.Tensor:
            situation_part = torch.cdist(rows[:, :d], memory_situations, p=1.0)
            action_part = torch.cdist(rows[:, d:], weighted, p=1.0)
            return situation_part + action_part

        def raw_search(rows: torch.Tensor, width: int) -> tuple[torch.Tensor, torch.Tensor]:
            if rows is flat:  # the full batch: share the situation part among each robot's K keys
                out_d, out_i = [], []
                for start in range(0, B, rows_per_block):
                    stop = min(B, start + rows_per_block)
                    situation_part = torch.cdist(queries[start:stop], memory_situations, p=1.0)  # (b, N)
                    action_part = torch.cdist(flat[start * K:stop * K, d:], weighted, p=1.0)  # (b K, N)
                    total = (action_part.view(stop - start, K, N) + situation_part[:, None, :]).view(-1, N)
                    values, indices = torch.topk(total, width, dim=1, largest=False, sorted=True)
                    out_d.append(values)
                    out_i.append(indices)
                return torch.cat(out_d), torch.cat(out_i)
            values, indices = torch.topk(distances_of(rows), width, dim=1, largest=False, sorted=True)
            return values, indices

        _, similar = search_with_ties(
            raw_search, flat, k, N, tie_break=self._key_matcher.tie_break, generator=self._key_matcher.generator
        )
        return similar.reshape(B, K, k)
