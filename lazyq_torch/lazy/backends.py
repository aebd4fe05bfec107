"""The two backends of the lazy-Q rule (docs/design.md §7.2): :class:`TorchStages`, the reference
(any device, any matcher), and :class:`CompiledStages`, the compiled CPU engine, used only inside
what :meth:`CompiledStages.supports` and equal to the reference bit for bit there.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from lazyq_torch.aggregators import masked_max, masked_mean, masked_min
from lazyq_torch.checks import all_finite
from lazyq_torch.lazy import kernel as decision_kernel
from lazyq_torch.lazy import rule as lazy_rule
from lazyq_torch.lazy.candidates import grid_candidates
from lazyq_torch.lazy.kernel import LazyKernel
from lazyq_torch.lazy.rule import LazyRule, Sets
from lazyq_torch.matchers import Matcher, kernels
from lazyq_torch.matchers.ties import draw_tie_seeds, search_with_ties
from lazyq_torch.memory import LazyMemory
from lazyq_torch.native import torch_threads

NEIGHBOUR_BOUND_MAX_ENTRIES = 20_000
"""Largest memory whose entries' k nearest keys (an N x N search, once) bound the compiled similar-set scans."""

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


class _Backend:
    """What both backends share: the matchers (the situation matcher filled), the values and the
    torch scoring of :func:`lazyq_torch.lazy.rule.decide` over their ``sets``."""

    def __init__(self, memory: LazyMemory, rule: LazyRule, situation_matcher: Matcher, key_matcher: Matcher) -> None:
        self.memory, self.rule = memory, rule
        self.situation_matcher, self.key_matcher = situation_matcher, key_matcher
        situation_matcher.reset()
        situation_matcher.add(memory.situations)
        key_matcher.reset()
        self.values: Optional[Tensor] = None

    def set_values(self, values: Tensor) -> None:
        """The per-entry values the similar sets gather."""
        self.values = values

    def decide(self, situations: Tensor) -> tuple[Tensor, Tensor]:
        return lazy_rule.decide(self, self.rule, self.values, situations)

    def act(self, situations: Tensor) -> Tensor:
        require_finite(situations)
        return self.decide(situations)[0]


class TorchStages(_Backend):
    """The reference: the rule's searches by the matchers themselves, in torch (any device).

    Args:
        memory: the (transformed) memory, on the decision's device.
        rule: the stage choices.
        situation_matcher, key_matcher: the two matchers (filled here: situations, keys).
    """

    path = "torch"

    def __init__(self, memory: LazyMemory, rule: LazyRule, situation_matcher: Matcher, key_matcher: Matcher) -> None:
        super().__init__(memory, rule, situation_matcher, key_matcher)
        key_matcher.add(memory.keys(rule.action_weight))
        self.grid = None if rule.grid is None else rule.grid.to(memory.device, torch.float32)

    def situation_search(self, situations: Tensor, width: int) -> Tensor:
        """Indices (n, width) of the nearest entries by situation, the situation matcher's ties."""
        return self.situation_matcher.search(situations, width)[1]

    def sets(self, situations: Tensor) -> Sets:
        """The candidates (the situation matcher's nearest first, or the grid), then the key
        matcher's k nearest keys of ``[s, w a_c]``."""
        if self.rule.candidates == "grid":
            ids, actions, valid = grid_candidates(
                self.grid, situations.shape[0], self.situation_matcher, situations.device
            )
        else:
            ids = self.situation_search(situations, self.rule.n_candidates)
            actions, valid = self.memory.actions[ids.clamp_min(0)], ids >= 0
        B, K, _ = actions.shape
        keys = torch.cat((situations[:, None, :].expand(B, K, -1), self.rule.action_weight * actions), dim=-1)
        _, similar = self.key_matcher.search(keys.reshape(B * K, keys.shape[-1]), self.rule.set_size)
        return Sets(ids, actions, valid, similar.reshape(B, K, self.rule.set_size))


class CompiledStages(_Backend):
    """The compiled engine: the rule's searches (and, for the built-in reductions, its scoring and,
    in ``act``, its pruned choice) in one call of :class:`~lazyq_torch.lazy.kernel.LazyKernel`.

    Args as :class:`TorchStages`; the memory is on CPU.
    """

    path = "compiled"

    @staticmethod
    def supports(
        rule: LazyRule, device: torch.device, situation_matcher: Matcher, key_matcher: Matcher
    ) -> Optional[str]:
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
        super().__init__(memory, rule, situation_matcher, key_matcher)
        self.neighbours = None
        if len(memory) <= NEIGHBOUR_BOUND_MAX_ENTRIES:
            keys = memory.keys(rule.action_weight)
            self.neighbours = kernels.l1_topk(keys, kernels.pack(keys), len(memory), rule.set_size)[1]
        self.weighted_actions = rule.action_weight * memory.actions
        self.kernel = LazyKernel(memory.situations, self.weighted_actions, neighbours=self.neighbours)
        self.aggregation = builtin_aggregation(rule)
        self._seeds = torch.empty(2, dtype=torch.int64, device=situation_matcher.generator.device)
        self.grid = self.weighted_grid = None
        if rule.candidates == "grid":  # proposed to every robot in the situation matcher's tie order
            self.grid = rule.grid.to(torch.float32).contiguous()
            self.weighted_grid = (rule.action_weight * self.grid).contiguous()
        self._table = memory.actions if self.grid is None else self.grid  # what candidates index
        # the kernel call's widths, order and grid: the same in every call
        self._options = {
            "n_candidates": rule.width,
            "set_size": rule.set_size,
            "order": rule.order,
            "grid": self.weighted_grid,
        }

    def set_values(self, values: Tensor) -> None:
        """The per-entry values the kernel aggregates (the prepared memory rebuilt with them)."""
        super().set_values(values)
        self.kernel = self.kernel.with_utilities(values)
        self._one_call: dict[tuple[int, int], bool] = {}

    def _threads(self) -> int:
        """Threads of a large call: the situation matcher's setting, else the caller's torch setting."""
        return int(getattr(self.situation_matcher, "n_threads", None) or torch.get_num_threads())

    def situation_search(self, situations: Tensor, width: int) -> Tensor:
        """A kernel search of the situations with the situation matcher's ties (its one draw)."""
        packed, n_keys, threads = self.kernel.packed, self.kernel.n_keys, self._threads()

        def raw_search(rows: Tensor, w: int) -> tuple[Tensor, Tensor]:
            return kernels.l1_topk(rows, packed, n_keys, w, n_threads=threads)

        matcher = self.situation_matcher
        queries = situations.to(torch.float32).contiguous()
        return search_with_ties(
            raw_search, queries, int(width), n_keys, tie_break=matcher.tie_break, generator=matcher.generator
        )[1]

    def _rules(self) -> dict[str, tuple[str, tuple[int, int]]]:
        """Both matchers' tie rules with this call's seeds (one draw from each random matcher's generator)."""
        rules = []
        for matcher in (self.situation_matcher, self.key_matcher):
            seeds = draw_tie_seeds(matcher.generator, self._seeds) if matcher.tie_break == "random" else (0, 0)
            rules.append((matcher.tie_break, seeds))
        return {"candidate_rule": rules[0], "key_rule": rules[1]}

    def _search(self, situations: Tensor, aggregation: Optional[str]):
        rules, threads = self._rules(), self._threads()
        # The kernel splits a large call over the threads itself; the small torch ops around it
        # run faster on one (two threads stall when another process holds a core).
        with torch_threads(1 if torch.get_num_threads() > 1 else None):
            return self.kernel.search(situations, aggregation=aggregation, n_threads=threads, **rules, **self._options)

    def sets(self, situations: Tensor) -> Sets:
        candidates, similar, _, _ = self._search(situations, None)
        return Sets(candidates, self._table[candidates.clamp_min(0)], candidates >= 0, similar)

    def decide(self, situations: Tensor) -> tuple[Tensor, Tensor]:
        if self.aggregation is None:  # a custom aggregator: torch scoring of the kernel's sets
            return super().decide(situations)
        candidates, _, bounds, best = self._search(situations, self.aggregation)
        return self._table[candidates.gather(1, best[:, None]).squeeze(1).clamp_min(0)], bounds

    def chooses_in_one_call(self, n_queries: int) -> bool:
        """Whether ``act`` takes :meth:`LazyKernel.choose` for this many robots (kernel scoring,
        float32 contiguous actions, a batch the kernel runs in one part)."""
        key = (n_queries, self._threads())
        known = self._one_call.get(key)
        if known is None:
            actions = self.memory.actions
            known = (
                self.aggregation is not None
                and actions.dtype == torch.float32
                and actions.is_contiguous()
                and self.kernel.parts(n_queries, self.rule.width, key[1]) == 1
            )
            self._one_call[key] = known
        return known

    def act(self, situations: Tensor) -> Tensor:
        if not self.chooses_in_one_call(situations.shape[0]):
            return super().act(situations)
        generators = (self.situation_matcher.generator, self.key_matcher.generator)
        states = [generator.get_state() for generator in generators]  # a refused call draws nothing
        queries = situations if situations.is_contiguous() else situations.contiguous()
        try:
            rules = self._rules()
            return self.kernel.choose(
                queries, aggregation=self.aggregation, action_table=self._table, **rules, **self._options
            )
        except ValueError as error:
            failure = error
        for generator, state in zip(generators, states):
            generator.set_state(state)
        require_finite(situations)  # the kernel's own message names its queries, not the situations
        raise failure


__all__ = [
    "NEIGHBOUR_BOUND_MAX_ENTRIES",
    "CompiledStages",
    "TorchStages",
    "builtin_aggregation",
    "delegates",
    "require_finite",
]
