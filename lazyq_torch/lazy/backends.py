"""Backends of the lazy-Q rule: who computes its searches, chosen by capability.

* :class:`TorchStages` (any device, any matcher): the candidates by the situation matcher's own
  search (or the grid), the similar sets either by the key matcher's own search of the keys
  ``[s, w a_c]`` (*generic*) or, when both matchers are exact L1 and let a consumer compute
  their searches (:attr:`~lazyq_torch.matchers.MatcherCapabilities.delegate`), by the factorised
  distance ``|s - s_i|_1 + w |a_c - a_i|_1`` (*fused*: the situation part shared by a robot's K
  candidates). Scoring by the torch stages of :mod:`lazyq_torch.lazy.rule`.
* :class:`CompiledStages` (CPU, where the decision kernel builds): both searches, with both
  matchers' tie rules and one seed draw from each matcher's generator, in one call of
  :class:`~lazyq_torch.lazy.kernel.LazyKernel`, equal bit for bit to the generic path over
  kernel matchers (key distances summed exactly as a plain L1 search of ``[s, w a_c]``). It
  supports (:meth:`CompiledStages.supports`): exact L1 matchers that delegate, memory candidates
  or an action grid (each robot's order drawn in the call as the torch stages draw it), any
  finite per-entry values, any situation transform (applied before it), K and
  k below :data:`~lazyq_torch.matchers.kernels.HEAP_MAX_WIDTH`. The built-in aggregations with either
  comparator order are scored in the same call (``mean`` summed in similar-set order, as
  :func:`~lazyq_torch.aggregators.masked_mean`) (and ``act`` takes
  :meth:`~lazyq_torch.lazy.kernel.LazyKernel.choose`, which prunes hopeless candidates under
  ``min``); other aggregators and orders are scored by the torch stages over its sets.

Outside what a backend supports the policy uses the torch stages: never a different rule.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from torch import Tensor

from lazyq_torch.aggregators import masked_max, masked_mean, masked_min
from lazyq_torch.checks import all_finite
from lazyq_torch.lazy import kernel as decision_kernel
from lazyq_torch.lazy import rule as lazy_rule
from lazyq_torch.lazy.candidates import grid_candidates
from lazyq_torch.lazy.kernel import LazyKernel
from lazyq_torch.lazy.rule import LazyRule, Sets
from lazyq_torch.matchers import FaissFlatMatcher, Matcher, kernels
from lazyq_torch.matchers.ties import draw_tie_seeds, search_with_ties
from lazyq_torch.memory import LazyMemory
from lazyq_torch.native import torch_threads

NEIGHBOUR_BOUND_MAX_ENTRIES = 20_000
"""Largest memory whose entries' k nearest keys the compiled path computes once (an N x N
search, ~1 s at this size on one core): they bound the similar-set scans. Larger memories scan
without the bound (same results)."""

_BUILTIN = {"min": masked_min, "mean": masked_mean, "max": masked_max}


def delegates(matcher: Matcher) -> bool:
    """Whether a consumer may compute ``matcher``'s searches itself: exact L1 that delegates."""
    caps = matcher.capabilities
    return caps.exact and caps.metric == "l1" and caps.delegate


def require_finite(situations: Tensor) -> None:
    """``ValueError`` unless every situation component is finite (what ``act`` promises)."""
    if not all_finite(situations):
        raise ValueError("situations must be finite (got NaN or inf)")


def builtin_aggregation(rule: LazyRule) -> Optional[str]:
    """The name of the rule's aggregation when it is one of the built-in reductions, else None."""
    name = rule.aggregator.name
    return name if rule.aggregator.reduction is _BUILTIN.get(name) else None


class TorchStages:
    """The rule's searches with torch and the matchers (any device).

    Args:
        memory: the (transformed) memory, on the decision's device.
        rule: the stage choices.
        situation_matcher, key_matcher: the two matchers (filled here).
        fused: factorised similar-set distances (needs :func:`delegates` for both matchers).
    """

    def __init__(self, memory: LazyMemory, rule: LazyRule, situation_matcher: Matcher, key_matcher: Matcher,
                 fused: bool) -> None:
        self.memory, self.rule, self.fused = memory, rule, bool(fused)
        self.situation_matcher, self.key_matcher = situation_matcher, key_matcher
        situation_matcher.reset()
        situation_matcher.add(memory.situations)
        key_matcher.reset()
        if not self.fused:
            key_matcher.add(memory.keys(rule.action_weight))
        self.weighted_actions = rule.action_weight * memory.actions
        self.grid = None if rule.grid is None else rule.grid.to(memory.device, torch.float32)
        self.values: Optional[Tensor] = None
        self.pruning: Optional[PessimisticPruning] = None
        self._few: Optional[tuple] = None  # _act_few's numpy views, where it applies
        self._one: Optional[tuple] = None  # act_one's, where act of one robot on CPU takes _act_few

    @property
    def path(self) -> str:
        return "torch, fused" if self.fused else "torch, generic"

    def set_values(self, values: Tensor) -> None:
        self.values = values
        self.pruning = PessimisticPruning.build(self.memory, self.rule, values, self.key_matcher, self.fused)
        aggregation = builtin_aggregation(self.rule)
        memory = self.memory
        self._few = None
        if (not self.fused and self.rule.candidates == "memory" and self.rule.order == "nearest"
                and aggregation in ("min", "max") and memory.device.type == "cpu" and values.device.type == "cpu"
                and values.ndim == 1 and values.is_floating_point()):
            # the values with the padded set entry's value appended (index -1: never counts, as
            # masked_min / masked_max)
            pessimistic = aggregation == "min"
            entry_values = values.detach().numpy()
            pad = np.array([np.inf if pessimistic else -np.inf], entry_values.dtype)
            self._few = (memory.actions.detach().numpy(), self.weighted_actions.detach().numpy(),
                         np.concatenate((entry_values, pad)), pessimistic)
        self._one = None
        if self._few is not None:
            if self.rule.width >= 1 and self._searches_every_set(self.rule.width, on_cpu=True):
                # act's choice for one robot on CPU (the _act_few branch): act_one's tables.
                # FAISS flat refuses a non-finite query before any draw (its small search, else its
                # checks): act then raises require_finite's error, the generators as they were
                checked = all(type(m) is FaissFlatMatcher for m in (self.situation_matcher, self.key_matcher))
                self._one = (*self._few, checked, self.rule.n_candidates, self.rule.set_size, memory.dim)

    @property
    def acts_on_one(self) -> bool:
        """Whether :meth:`act_one` applies (``act`` of one robot on CPU takes :meth:`_act_few`)."""
        return self._one is not None

    # ------------------------------------------------------------------ stages 2 and 3
    def situation_search(self, situations: Tensor, width: int) -> Tensor:
        """Indices (n, width) of the nearest entries by situation, the situation matcher's ties."""
        return self.situation_matcher.search(situations, width)[1]

    def candidates(self, situations: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Stage 2: candidate ids (B, K), actions (B, K, 2), validity (B, K)."""
        if self.rule.candidates == "grid":
            return grid_candidates(self.grid, situations.shape[0], self.situation_matcher, situations.device)
        _, ids = self.situation_matcher.search(situations, self.rule.n_candidates)  # nearest first
        return ids, self.memory.actions[ids.clamp_min(0)], ids >= 0

    def sets(self, situations: Tensor) -> Sets:
        ids, actions, valid = self.candidates(situations)
        if self.fused:
            similar = self._similar_sets_fused(situations, actions)
        else:
            B, K, _ = actions.shape
            keys = torch.cat((situations[:, None, :].expand(B, K, -1), self.rule.action_weight * actions), dim=-1)
            _, similar = self.key_matcher.search(keys.reshape(B * K, keys.shape[-1]), self.rule.set_size)
            similar = similar.reshape(B, K, self.rule.set_size)
        return Sets(ids, actions, valid, similar)

    def _similar_sets_fused(self, queries: Tensor, candidate_actions: Tensor) -> Tensor:
        """Stage 3 by the factorised key distance, with the key matcher's tie rule.

        ``|[s, w a_c] - [s_i, w a_i]|_1 = |s - s_i|_1 + w |a_c - a_i|_1``: the situation part is
        computed once per robot and broadcast over its K candidates.
        """
        B, K, _ = candidate_actions.shape
        k = self.rule.set_size
        memory_situations, weighted = self.memory.situations, self.weighted_actions
        N = memory_situations.shape[0]
        flat = torch.cat((queries[:, None, :].expand(B, K, -1), self.rule.action_weight * candidate_actions), dim=-1)
        flat = flat.reshape(B * K, flat.shape[-1])
        d = queries.shape[1]
        if B == 0:
            return torch.empty((0, K, k), dtype=torch.int64, device=queries.device)
        rows_per_block = max(1, (64 * 2**20) // (4 * K * N))  # a block's (rows, K, N) distances: ~64 MB

        def raw_search(rows: Tensor, width: int) -> tuple[Tensor, Tensor]:
            if rows is not flat:  # a re-search of tied rows: the same sums, row by row
                total = torch.cdist(rows[:, :d], memory_situations, p=1.0) + torch.cdist(rows[:, d:], weighted, p=1.0)
                return torch.topk(total, width, dim=1, largest=False, sorted=True)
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

        _, similar = search_with_ties(raw_search, flat, k, N, tie_break=self.key_matcher.tie_break,
                                      generator=self.key_matcher.generator)
        return similar.reshape(B, K, k)

    # ------------------------------------------------------------------ the decision
    def decide(self, situations: Tensor) -> tuple[Tensor, Tensor]:
        return lazy_rule.decide(self, self.rule, self.values, situations)

    def _searches_every_set(self, n_rows: int, on_cpu: bool) -> bool:
        """Whether ``act`` searches all ``n_rows`` similar sets (B K) in one call rather than
        pruning them: few of them, unless the CPU pruning would skip more key components
        (B K N (D + 2)) than its rounds cost."""
        pruned_on_cpu = self.pruning is not None and self.pruning.on_cpu and on_cpu
        work = n_rows * len(self.memory) * (self.memory.dim + 2)
        return n_rows <= PessimisticPruning.MIN_ROWS and not (pruned_on_cpu and work >= PessimisticPruning.FEW_ROWS_WORK)

    def act(self, situations: Tensor) -> Tensor:
        require_finite(situations)
        n_rows = situations.shape[0] * self.rule.width
        on_cpu = situations.device.type == "cpu" and not situations.requires_grad
        if self._searches_every_set(n_rows, on_cpu):
            if self._few is not None and on_cpu and n_rows:  # every set in one call
                return self._act_few(situations)
            return self.decide(situations)[0]
        if self.pruning is None:
            return self.decide(situations)[0]
        if self.pruning.on_cpu and on_cpu:
            return self.pruning.act_on_cpu(self, situations)
        ids, actions, valid = self.candidates(situations)
        best = self.pruning.choose(self, situations, ids, actions, valid)
        return actions[torch.arange(best.shape[0], device=best.device), best]

    def act_one(self, situation: Tensor) -> Tensor:
        """``act`` of one robot: situation (1, D) float32, contiguous, on CPU, no gradient; only
        where :attr:`acts_on_one`. :meth:`_act_few` for B = 1 (the same two searches, the same
        keys bit for bit, the same draws), with its key buffer kept between calls, and the
        finiteness check left to FAISS flat's own refusal (before any draw) where both matchers
        are FAISS flat: the same error as ``act``'s (:func:`require_finite`).

        Returns:
            action (1, 2) float32, ``decide``'s.
        """
        actions, weighted, values, pessimistic, checked, width, k, dim = self._one
        if not checked:
            require_finite(situation)
        try:
            ids = self.situation_matcher.search(situation, width)[1].numpy()[0]  # (K,), nearest first
        except ValueError as error:  # a non-finite situation (FAISS's message): act's error
            failure = error
        else:
            failure = None
        if failure is not None:
            require_finite(situation)
            raise failure
        own = _proposing(ids)
        # the key buffer and its tensor, taken out while in use (dict.pop is atomic: a call in
        # another thread makes its own)
        scratch = self.__dict__.pop("_one_keys", None)
        if scratch is None:
            buffer = np.empty((width, dim + 2), np.float32)
            scratch = (buffer, torch.from_numpy(buffer))
        keys, keys_tensor = scratch
        keys[:, :dim] = situation.numpy()  # [s, w a_c], as sets' torch.cat
        keys[:, dim:] = weighted[own]
        similar = self.key_matcher.search(keys_tensor, k)[1].numpy()  # (K, k), -1: padding
        self._one_keys = scratch
        best = _chosen(ids[None], own[None], similar, values, pessimistic, padded=own is not ids)
        return torch.from_numpy(actions[best])

    def _act_few(self, situations: Tensor) -> Tensor:
        """:func:`~lazyq_torch.lazy.rule.decide`'s actions for a few robots (B K <= 64) with the
        generic searches, a ``min`` or ``max`` aggregation and the ``nearest`` order: the same two
        searches in the same order (the same draws, the same keys bit for bit), the glue between
        them in numpy, where a torch op costs microseconds, as much as a FAISS search of a row.

        Args:
            situations: (B, D) float32 on CPU, finite.

        Returns:
            actions (B, 2) float32, those of ``decide``.
        """
        actions, weighted, values, pessimistic = self._few
        n_robots, width, k = situations.shape[0], self.rule.n_candidates, self.rule.set_size
        ids = self.situation_matcher.search(situations, width)[1].numpy()  # (B, K), nearest first
        own = _proposing(ids)
        dim = situations.shape[1]
        keys = np.empty((n_robots, width, dim + 2), np.float32)  # [s, w a_c], as sets' torch.cat
        keys[:, :, :dim] = situations.numpy()[:, None, :]
        keys[:, :, dim:] = weighted[own]
        similar = self.key_matcher.search(torch.from_numpy(keys.reshape(n_robots * width, dim + 2)), k)[1].numpy()
        return torch.from_numpy(actions[_chosen(ids, own, similar, values, pessimistic, padded=own is not ids)])


def _proposing(ids: np.ndarray) -> np.ndarray:
    """The memory entries whose actions candidates ``ids`` (-1: padding) propose: padding
    proposes entry 0's (``clamp_min(0)``, as :func:`~lazyq_torch.lazy.rule.decide`); ``ids``
    itself when nothing is padded."""
    return np.maximum(ids, 0) if ids.min() < 0 else ids


def _chosen(ids: np.ndarray, own: np.ndarray, similar: np.ndarray, values: np.ndarray,
            pessimistic: bool, padded: bool) -> np.ndarray:
    """The chosen entries (B,) of :meth:`TorchStages._act_few` and :meth:`~TorchStages.act_one`.

    Args:
        ids, own: (B, K) the candidates (-1: padding) and the entries they propose.
        similar: (B K, k) each candidate's similar set (-1: padding, which takes the value
            appended to ``values`` and so never counts: ``masked_min`` / ``masked_max``).
        values: the entries' values, the padding's appended.
        pessimistic: ``min`` over a set (else ``max``).
        padded: whether some candidate is padding.

    Each robot's first candidate of greatest bound (the nearest: the comparator's ``nearest``
    order); a padded candidate never.
    """
    set_values = values[similar]
    bounds = (set_values.min(axis=1) if pessimistic else set_values.max(axis=1)).reshape(ids.shape)
    if padded:
        bounds[ids < 0] = -np.inf
    return own[np.arange(ids.shape[0]), bounds.argmax(axis=1)]


class PessimisticPruning:
    """``act`` of the generic path (the key matcher does the searches) under ``min``, searching
    only the similar sets that could change the choice; the same actions as :func:`decide`.

    With the comparator's ``nearest`` order the choice is the first candidate of greatest bound,
    so a candidate whose bound cannot exceed the best bound of the candidates before it never
    matters. Upper bounds come from the values: a ``min`` over a set is at most ``max(v)``, and at
    most ``t`` (the most common value) when the set surely holds an entry of value ``<= t``: when
    fewer than k entries have a value above ``t``, or when the candidate's own entry (value
    ``<= t``, at key distance ``|s - s_c|_1``: its action term is 0) is nearer than the k-th
    nearest of the entries above ``t`` (the set then cannot consist of k of them). Distances for
    these bounds are computed here (numpy and ``torch.cdist`` on CPU, :meth:`act_on_cpu`; torch
    elsewhere, :meth:`choose`), factorised as ``|s - s_i|_1 + w |a_c - a_i|_1``, and compared
    with a relative margin far above float32 rounding, so they only decide what to skip.
    The similar sets searched are rows of the one call :func:`decide` would make (its tie seeds,
    drawn once, and row numbers ``b K + j``: :meth:`~lazyq_torch.matchers.Matcher.search`'s
    ``seeds`` / ``rows``), in three rounds: every robot's first candidate, then each robot's next
    candidate that could beat its best, then all that still could.

    Used when the key matcher is exact L1 and does its own searches (FAISS flat, a user's exact
    matcher), the candidates are memory entries, the aggregation is the built-in ``min`` with
    the ``nearest`` order, and at most a quarter of the entries have a value above the most
    common one (sign and count utilities: the entries with a positive reward).
    """

    ROUNDS = (1, 1, None)
    """Candidates per robot searched in each round (None: every remaining one)."""

    MIN_ROWS = 64
    """Up to this many similar sets (B K) ``act`` searches them all in one call: the rounds'
    per-call costs would exceed what they skip."""

    FEW_ROWS_WORK = 1 << 21
    """From this many key components searched (B K N (D + 2)) on, even a call of at most
    :attr:`MIN_ROWS` similar sets is pruned on CPU (:meth:`act_on_cpu`): each skipped set then
    saves more than a round costs (one robot at N = 10k: 0.67 vs 0.82 ms; at N = 600 the one call
    is 3x faster)."""

    MAX_ABOVE_SHARE = 0.25
    """Largest share of entries above the most common value for which pruning is used."""

    def __init__(self, memory: LazyMemory, rule: LazyRule, values: Tensor, threshold: float) -> None:
        self.rule, self.values = rule, values
        self.threshold = threshold
        self.top = float(values.max())
        self.memory_situations = memory.situations
        self.low = values <= threshold  # (N,) entries that cap a set's min at t
        above = ~self.low
        self.n_above = int(above.sum())
        self.above_situations = memory.situations[above]
        self.above_actions = (rule.action_weight * memory.actions)[above]
        self.margin = 1e-4 + (memory.dim + 2) * 2.0**-22  # relative, >> float32 rounding of a sum
        # similar sets of k <= N entries are never padded: min is then a plain amin
        self.full_sets = rule.set_size <= len(memory)
        # act_on_cpu's numpy views (a CPU memory and values)
        self.on_cpu = memory.device.type == "cpu" and values.device.type == "cpu"
        if self.on_cpu:
            self._actions_np = memory.actions.detach().numpy()
            self._weighted_np = (rule.action_weight * memory.actions).detach().numpy()
            self._above_actions_np = self.above_actions.detach().numpy()
            self._low_np = self.low.numpy()
            self._values_np = values.detach().numpy()

    @classmethod
    def build(cls, memory: LazyMemory, rule: LazyRule, values: Optional[Tensor], key_matcher: Matcher,
              fused: bool) -> Optional["PessimisticPruning"]:
        """The pruning of this configuration, or None where it does not apply."""
        caps = key_matcher.capabilities
        if (fused or values is None or builtin_aggregation(rule) != "min" or rule.order != "nearest"
                or rule.candidates != "memory" or not (caps.exact and caps.metric == "l1")
                or values.numel() == 0 or not all_finite(values)):
            return None
        distinct, counts = torch.unique(values, return_counts=True)
        threshold = distinct[counts.argmax()]
        if float((values > threshold).float().mean()) > cls.MAX_ABOVE_SHARE:
            return None
        return cls(memory, rule, values, float(threshold))

    def upper_bounds(self, situations: Tensor, ids: Tensor, weighted: Tensor, valid: Tensor) -> Tensor:
        """(B, K) upper bounds of the candidates' ``min`` bounds (``-inf`` for padding);
        ``weighted``: (B, K, 2) the candidates' actions times w."""
        B, K = ids.shape
        k = self.rule.set_size
        if self.n_above < k:  # no similar set can be k entries above t
            surely = valid
        else:
            own = ids.clamp_min(0)
            own_distance = (situations[:, None, :] - self.memory_situations[own]).abs().sum(-1)  # (B, K)
            chunk = max(1, (4 * 2**20) // max(1, K * self.n_above))
            kth = []
            for start in range(0, B, chunk):
                stop = min(B, start + chunk)
                situation_part = torch.cdist(situations[start:stop], self.above_situations, p=1.0)  # (b, P)
                action_part = torch.cdist(weighted[start:stop], self.above_actions[None], p=1.0)  # (b, K, P)
                kth.append((action_part + situation_part[:, None, :]).kthvalue(k, dim=-1).values)
            kth = kth[0] if len(kth) == 1 else torch.cat(kth)
            surely = valid & self.low[own] & (own_distance * (1 + self.margin) < kth * (1 - self.margin))
        bounds = torch.where(surely, self.threshold, self.top)
        return bounds.masked_fill_(~valid, float("-inf"))

    def act_on_cpu(self, stages: "TorchStages", situations: Tensor) -> Tensor:
        """The chosen actions (B, 2) of situations (B, D) on CPU: the candidates and
        :meth:`choose`'s rounds with their bookkeeping in numpy (where a small op costs a
        fraction of a torch op's microseconds), the same searches in the same order with the same
        seeds and rows, so the same actions as :meth:`choose` and ``decide``."""
        B, K, k = situations.shape[0], self.rule.n_candidates, self.rule.set_size
        matcher = stages.key_matcher
        distances, ids = stages.situation_matcher.search(situations, K)  # (B, K), as candidates()
        ids = ids.numpy()
        valid = ids >= 0
        own = _proposing(ids)
        seeds = draw_tie_seeds(matcher.generator) if matcher.tie_break == "random" else None  # decide's one draw
        queries = situations.numpy()
        weighted = self._weighted_np[own]  # (B, K, 2): w a_c, bit for bit as w * actions
        # a candidate's own key distance |s - s_c|_1 is its situation distance (action term 0)
        upper = self._upper_bounds_np(situations, distances.numpy(), own, weighted, valid).reshape(-1)  # row b K + j
        bounds = np.full(B * K, -np.inf)  # float64: every value exactly
        pending = valid.reshape(-1).copy()
        for quota in self.ROUNDS:
            if quota is None:
                chosen = pending & (upper > np.repeat(bounds.reshape(B, K).max(axis=1), K))
            else:  # each robot's first `quota` pending candidates (nearest first) that could win
                pending &= (upper.reshape(B, K) > bounds.reshape(B, K).max(axis=1, keepdims=True)).reshape(-1)
                chosen = pending & (np.cumsum(pending.reshape(B, K), axis=1) <= quota).reshape(-1)
            rows = np.flatnonzero(chosen)
            if rows.size == 0:
                break
            keys = np.concatenate((queries[rows // K], weighted.reshape(-1, 2)[rows]), axis=1)
            similar = matcher.search(torch.from_numpy(keys), k, seeds=seeds, rows=torch.from_numpy(rows))[1].numpy()
            if self.full_sets:
                bounds[rows] = self._values_np[similar].min(axis=1)
            else:  # masked_min
                set_values = self._values_np[np.maximum(similar, 0)]
                set_values[similar < 0] = np.inf
                bounds[rows] = set_values.min(axis=1)
            pending[rows] = False
        best = bounds.reshape(B, K).argmax(axis=1)
        return torch.from_numpy(self._actions_np[own[np.arange(B), best]])

    def _upper_bounds_np(self, situations: Tensor, own_distance: np.ndarray, own: np.ndarray, weighted: np.ndarray,
                         valid: np.ndarray) -> np.ndarray:
        """:meth:`upper_bounds` in numpy (float64 (B, K)), with the candidates' own distances
        ``own_distance`` (B, K) given (the situation search's); its distances only decide what
        to skip, with the margin far above the rounding of any summation order."""
        B, K = own.shape
        k = self.rule.set_size
        if self.n_above < k:
            surely = valid
        else:
            situation_part = torch.cdist(situations, self.above_situations, p=1.0).numpy()  # (B, P)
            above_rotation, above_forward = self._above_actions_np[:, 0], self._above_actions_np[:, 1]
            chunk = max(1, (4 * 2**20) // max(1, K * self.n_above))
            kth = np.empty((B, K), np.float32)
            for start in range(0, B, chunk):
                stop = min(B, start + chunk)
                total = np.abs(weighted[start:stop, :, 0, None] - above_rotation)  # (b, K, P) action part
                total += np.abs(weighted[start:stop, :, 1, None] - above_forward)
                total += situation_part[start:stop, None, :]
                kth[start:stop] = np.partition(total, k - 1, axis=-1)[..., k - 1]
            surely = valid & self._low_np[own] & (own_distance * (1 + self.margin) < kth * (1 - self.margin))
        bounds = np.where(surely, self.threshold, self.top)
        bounds[~valid] = -np.inf
        return bounds

    def choose(self, stages: "TorchStages", situations: Tensor, ids: Tensor, actions: Tensor, valid: Tensor) -> Tensor:
        """(B,) the index of each robot's chosen candidate, as ``compare`` of the full bounds."""
        B, K = ids.shape
        k, matcher, w = self.rule.set_size, stages.key_matcher, self.rule.action_weight
        seeds = draw_tie_seeds(matcher.generator) if matcher.tie_break == "random" else None  # decide's one draw
        weighted = w * actions
        upper = self.upper_bounds(situations, ids, weighted, valid).view(-1)  # flat: row b K + j
        bounds = torch.full_like(upper, float("-inf"))
        pending = valid.reshape(-1).clone()
        for quota in self.ROUNDS:
            if quota is None:
                chosen = pending & (upper > bounds.view(B, K).amax(dim=1).repeat_interleave(K))
            else:  # each robot's first `quota` pending candidates (nearest first) that could win
                best = bounds.view(B, K).amax(dim=1, keepdim=True)
                pending &= (upper.view(B, K) > best).view(-1)
                chosen = pending & (pending.view(B, K).cumsum(dim=1) <= quota).view(-1)
            rows = chosen.nonzero().squeeze(1)
            if rows.numel() == 0:
                break
            robot = rows // K
            keys = torch.cat((situations[robot], weighted.view(-1, 2)[rows]), dim=-1)
            _, similar = matcher.search(keys, k, seeds=seeds, rows=rows)
            if self.full_sets:
                bounds[rows] = self.values[similar].amin(dim=-1)
            else:
                bounds[rows] = self.rule.aggregator(self.values[similar.clamp_min(0)], similar >= 0)
            pending[rows] = False
        return bounds.view(B, K).argmax(dim=1)


class CompiledStages:
    """The rule's searches (and, for the built-in reductions, its scoring) in the compiled call.

    Args as :class:`TorchStages`; the memory is on CPU.
    """

    path = "compiled"

    @staticmethod
    def supports(rule: LazyRule, device: torch.device, situation_matcher: Matcher, key_matcher: Matcher) -> Optional[str]:
        """None when this backend computes ``rule`` exactly on ``device``, else why not."""
        if device.type != "cpu":
            return f"the compiled kernels run on CPU, the queries are on {device}"
        if not (delegates(situation_matcher) and delegates(key_matcher)):
            return "the matchers do not delegate exact L1 searches (e.g. FAISS, IVF, p != 1, a user's matcher)"
        if not (rule.width < kernels.HEAP_MAX_WIDTH and rule.set_size < kernels.HEAP_MAX_WIDTH):
            return f"n_candidates and set_size must be below {kernels.HEAP_MAX_WIDTH}"
        if not (kernels.available() and decision_kernel.available()):
            return "the compiled kernels are unavailable (LAZYQ_KERNELS=0 or no C compiler)"
        return None

    def __init__(self, memory: LazyMemory, rule: LazyRule, situation_matcher: Matcher, key_matcher: Matcher) -> None:
        self.memory, self.rule = memory, rule
        self.situation_matcher, self.key_matcher = situation_matcher, key_matcher
        situation_matcher.reset()
        situation_matcher.add(memory.situations)
        key_matcher.reset()
        self.neighbours = None
        if len(memory) <= NEIGHBOUR_BOUND_MAX_ENTRIES:
            # Each entry's k nearest keys bound the k-th distance of a robot's key with that
            # entry's action, so the similar-set scans skip most entries (exact results).
            keys = memory.keys(rule.action_weight)
            self.neighbours = kernels.l1_topk(keys, kernels.pack(keys), len(memory), rule.set_size)[1]
        self.weighted_actions = rule.action_weight * memory.actions
        self.kernel = LazyKernel(memory.situations, self.weighted_actions, neighbours=self.neighbours)
        self.aggregation = builtin_aggregation(rule)
        self._seeds = torch.empty(2, dtype=torch.int64, device=situation_matcher.generator.device)
        self.grid = self.weighted_grid = None
        if rule.candidates == "grid":
            # Grid actions are no memory entry's: the kernel proposes them to every robot, in an
            # order drawn by the situation matcher's tie rule (as the torch stages' grid_order).
            self.grid = rule.grid.to(torch.float32).contiguous()
            self.weighted_grid = (rule.action_weight * self.grid).contiguous()
        self.values: Optional[Tensor] = None

    def set_values(self, values: Tensor) -> None:
        """The per-entry values the kernel aggregates (rebuilds the prepared memory with them;
        its ``mean`` sums in similar-set order, as :func:`~lazyq_torch.aggregators.masked_mean`)."""
        self.values = values
        self.kernel = self.kernel.with_utilities(values)
        self._one_call: dict[tuple[int, int], bool] = {}

    def _threads(self) -> int:
        """Threads of a large call: the situation matcher's setting, else the caller's torch setting."""
        return int(getattr(self.situation_matcher, "n_threads", None) or torch.get_num_threads())

    def situation_search(self, situations: Tensor, width: int) -> Tensor:
        """A kernel search of the situations with the situation matcher's ties (its one draw)."""
        packed, n_keys = self.kernel.packed, self.kernel.n_keys
        queries = situations.to(torch.float32).contiguous()
        threads = self._threads()

        def raw_search(rows: Tensor, w: int) -> tuple[Tensor, Tensor]:
            return kernels.l1_topk(rows, packed, n_keys, w, n_threads=threads)

        matcher = self.situation_matcher
        return search_with_ties(raw_search, queries, int(width), n_keys, tie_break=matcher.tie_break,
                                generator=matcher.generator)[1]

    def _rules(self) -> list[tuple[str, tuple[int, int]]]:
        """Each matcher's tie rule and the seeds of this call (one draw from its generator; with
        grid candidates the situation matcher's rule orders the grid, as the torch stages do)."""
        rules = []
        for matcher in (self.situation_matcher, self.key_matcher):
            seeds = draw_tie_seeds(matcher.generator, self._seeds) if matcher.tie_break == "random" else (0, 0)
            rules.append((matcher.tie_break, seeds))
        return rules

    def _search(self, situations: Tensor, aggregation: Optional[str]):
        rules = self._rules()
        threads = self._threads()
        # The kernel splits a large call over the threads itself; the small torch ops around it
        # run faster on one (DESIGN §8: two threads stall when another process holds a core).
        with torch_threads(1 if torch.get_num_threads() > 1 else None):
            return self.kernel.search(situations, self.rule.width, self.rule.set_size, candidate_rule=rules[0],
                                      key_rule=rules[1], aggregation=aggregation, order=self.rule.order,
                                      n_threads=threads, grid=self.weighted_grid)

    def sets(self, situations: Tensor) -> Sets:
        candidates, similar, _, _ = self._search(situations, None)
        actions = (self.grid if self.grid is not None else self.memory.actions)[candidates.clamp_min(0)]
        return Sets(candidates, actions, candidates >= 0, similar)

    def decide(self, situations: Tensor) -> tuple[Tensor, Tensor]:
        if self.aggregation is None:  # a custom aggregator: torch scoring of the kernel's sets
            return lazy_rule.decide(self, self.rule, self.values, situations)
        candidates, _, bounds, best = self._search(situations, self.aggregation)
        table = self.grid if self.grid is not None else self.memory.actions
        return table[candidates.gather(1, best[:, None]).squeeze(1).clamp_min(0)], bounds

    def chooses_in_one_call(self, n_queries: int) -> bool:
        """Whether ``act`` takes :meth:`LazyKernel.choose` for this many robots: scoring in the
        kernel, float32 contiguous actions, and a batch the kernel would run in one part."""
        key = (n_queries, self._threads())
        known = self._one_call.get(key)
        if known is None:
            actions = self.memory.actions
            known = (self.aggregation is not None and actions.dtype == torch.float32 and actions.is_contiguous()
                     and self.kernel.parts(n_queries, self.rule.width, key[1]) == 1)
            self._one_call[key] = known
        return known

    def act(self, situations: Tensor) -> Tensor:
        if not self.chooses_in_one_call(situations.shape[0]):
            require_finite(situations)
            return self.decide(situations)[0]
        rules = self._rules()
        try:
            return self.kernel.choose(situations if situations.is_contiguous() else situations.contiguous(),
                                      self.rule.width, self.rule.set_size, candidate_rule=rules[0], key_rule=rules[1],
                                      aggregation=self.aggregation, order=self.rule.order,
                                      action_table=self.memory.actions if self.grid is None else self.grid,
                                      grid=self.weighted_grid)
        except ValueError as error:
            failure = error
        require_finite(situations)  # the kernel's own message names its queries, not the situations
        raise failure


__all__ = ["NEIGHBOUR_BOUND_MAX_ENTRIES", "CompiledStages", "PessimisticPruning", "TorchStages", "builtin_aggregation",
           "delegates"]
