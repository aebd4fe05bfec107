"""Beyond the paper: configurable variants of lazy Q-learning (docs/beyond.md, project issue 6).

:class:`~lazyq_torch.policies.lazy_q.LazyQPolicy` (the paper's algorithm, DESIGN.md section 4)
stays the reference and the default. :class:`VariantLazyQPolicy` keeps its four steps
(situation matcher, similar sets in the key space ``[s, w a]``, aggregator, action comparator)
and makes each choice the paper fixes a constructor argument, so that every variant is a config
(``conf/policy/lazy_<variant>.yaml``), never a copy (STYLE.md rule 8). With its defaults it is
the paper's decision rule (same candidates, same similar sets, same bounds, same choice).

What a variant learns from is what the paper's learner learns from: the memory's situations,
actions, next situations, team rewards (utilities) and team counts; at test time it sees only its
own situations. No variant reads the simulator or uses hand-written knowledge of the task.

Options (each answers a question the paper leaves open):

* ``utility``: the value of entry j, ``"sign"`` (the paper: the team reward
  ``sign(count_j - count_{j-1})``) or ``"count"`` (the team count after the step, the paper's
  stored M, which is the objective itself: targets observed per step).
* ``discount`` / ``n_sweeps``: a value computed over the memory's own transitions (section 5:
  "an exact Q could be used ... in a way very similar to Dyna-Q"). ``Q_0 = u`` and each sweep
  sets ``Q(j) = u_j + discount * V(s'_j)``, V being the decision rule's own best bound at
  ``s'_j`` over similar sets that now hold Q. The candidates and similar sets of the N next
  situations are searched once; a sweep is a gather and two reductions. ``discount = 0`` is the
  paper's one-step utility.
* ``baseline="situation"``: subtract from each value the mean value of the entries nearest by
  situation alone (an advantage ``Q(s, a) - V(s)``), so that a similar set scores what its
  actions did, not how good its situations were.
* ``candidates``: ``"memory"`` (the paper: the actions of the K nearest entries) or ``"grid"``
  (a fixed ``grid_rotations x grid_forwards`` grid of normalised actions, the same for every
  situation, so that a robot is not limited to the few actions stored near it).
* ``secondary``: the order of candidates with equal bounds, ``"nearest"`` (the paper: nearest to
  s) or ``"mean"`` (largest mean value of the similar set first, then nearest). With sign
  utilities the lower bound takes 3 values, so most decisions are ties.
* ``aggregation``: the variant's own reduction over a similar set (``min``, ``mean``, ``max``);
  set, it takes precedence over ``aggregator`` (which the experiments inject from the job's
  ``aggregator`` group), so a variant config is complete by itself.
* ``set_size_rule="coherence"``: k is chosen from ``coherence_set_sizes`` by the section 4
  analysis of the memory itself (:func:`coherent_set_size`), not fixed by hand.
* ``ring_smoothing``: sigma (in sectors) of a circular Gaussian blur of each sensor ring of the
  situations, memory and queries alike, before any matching (:func:`smooth_rings`). L1 over raw
  rings treats sector i and sector i + 1 as unrelated dimensions: one target seen in sector 3
  is as far from the same target in sector 4 as from one behind the robot, so a 900-entry
  memory generalises across bearings only through exact sector hits. The blur makes nearby
  bearings near. It uses the ring's layout (DESIGN.md section 2: sector i neighbours i +/- 1,
  cyclically), which is a property of the sensor, not of the task; nothing else changes.

Every option is batched: a decision is a few tensor operations over (B, K, k), with no Python
loop over robots or candidates.
"""

from __future__ import annotations

from typing import Optional, Sequence, Union

import torch

from lazyq_torch.aggregators import Aggregator
from lazyq_torch.coherence import coherence, incoherent_analytic
from lazyq_torch.matchers.ties import search_with_ties
from lazyq_torch.memory import LazyMemory
from lazyq_torch.policies.lazy_q import LazyQPolicy, MatcherSpec

__all__ = ["VariantLazyQPolicy", "action_grid", "coherent_set_size", "smooth_rings", "UTILITIES", "BASELINES", "SET_SIZE_RULES",
           "CANDIDATES", "SECONDARIES"]

UTILITIES = ("sign", "count")
CANDIDATES = ("memory", "grid")
SECONDARIES = ("nearest", "mean")
BASELINES = ("none", "situation")
SET_SIZE_RULES = ("fixed", "coherence")

# Largest (A, N) table of action distances kept per policy (float32, 64 MB).
_ACTION_TABLE_ELEMENTS = 2**24


def action_grid(n_rotations: int, n_forwards: int, device: Union[str, torch.device] = "cpu") -> torch.Tensor:
    """A fixed grid of normalised actions.

    Args:
        n_rotations: number of rotations, evenly spaced in [-1, 1] (1 gives rotation 0).
        n_forwards: number of forward fractions, evenly spaced in [0, 1] (1 gives forward 1).

    Returns:
        (n_rotations * n_forwards, 2) float32, rotation-major.

    >>> action_grid(3, 2).tolist()
    [[-1.0, 0.0], [-1.0, 1.0], [0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]]
    """
    if n_rotations < 1 or n_forwards < 1:
        raise ValueError(f"the action grid needs >= 1 rotation and forward, got {n_rotations} x {n_forwards}")
    rotations = torch.linspace(-1.0, 1.0, n_rotations) if n_rotations > 1 else torch.zeros(1)
    forwards = torch.linspace(0.0, 1.0, n_forwards) if n_forwards > 1 else torch.ones(1)
    grid = torch.stack(torch.meshgrid(rotations, forwards, indexing="ij"), dim=-1).reshape(-1, 2)
    return grid.to(device=device, dtype=torch.float32)


def smooth_rings(situations: torch.Tensor, sigma: float, n_sectors: int) -> torch.Tensor:
    """Circular Gaussian blur of every ring of ``n_sectors`` sectors (a ring-sensor similarity).

    Each ring of the situation (D = n_rings * n_sectors) is multiplied by the (S, S) circulant
    matrix ``W[i, j] = exp(-d(i, j)^2 / (2 sigma^2))``, columns normalised to sum 1, with
    ``d(i, j) = min(|i - j|, S - |i - j|)``. Sums of proximities per ring are kept; zero rings
    (nothing sensed) stay zero.

    Args:
        situations: (..., D) float32, D a multiple of ``n_sectors``.
        sigma: the blur's width in sectors (> 0).
        n_sectors: S.

    Returns:
        (..., D) float32.

    >>> smooth_rings(torch.tensor([[1.0, 0.0, 0.0, 0.0]]), 1.0, 4).sum().item()
    1.0
    """
    if not sigma > 0:
        raise ValueError(f"ring_smoothing must be > 0, got {sigma}")
    D = situations.shape[-1]
    if n_sectors < 1 or D % n_sectors:
        raise ValueError(f"situation dimension {D} is not a multiple of the ring's {n_sectors} sectors")
    i = torch.arange(n_sectors, device=situations.device)
    gap = (i[:, None] - i[None, :]).abs()
    gap = torch.minimum(gap, n_sectors - gap).to(torch.float32)
    weights = torch.exp(-0.5 * (gap / float(sigma)) ** 2)
    weights = weights / weights.sum(0, keepdim=True)
    rings = situations.to(torch.float32).reshape(*situations.shape[:-1], D // n_sectors, n_sectors)
    return (rings @ weights).reshape(situations.shape)


def coherent_set_size(memory: LazyMemory, set_sizes: Sequence[int] = range(2, 11), action_weight: float = 1.0,
                      seed: int = 0) -> int:
    """The set size whose negative sets are most coherent (section 4, Fig. 3 and 4).

    For each k, the fraction of negative sets of the real memory P-(k) is compared with an
    incoherent memory's, exactly ``1 - (1 - p-)^k``: the relative deficit
    ``1 - P-(k) / P-_incoherent(k)`` is the share of the chance negatives that the memory avoids
    because its negative entries lie in regions. The absolute difference grows with k almost
    everywhere (Fig. 4: "gain is directly proportional ... to the size of the set"); the relative
    one peaks (at k of about 6 to 8 on the Fig. 9 memories) where pooling more entries stops
    adding coherence faster than it adds chance. The k with the largest relative deficit is
    returned; ties go to the smaller k, and a memory without negative entries gives the smallest k.

    Args:
        memory: the lazy memory (N entries); set sizes above N are dropped.
        set_sizes: candidate k values.
        action_weight: w of the key space.
        seed: tie-breaking seed of the coherence matcher.

    Returns:
        k, an int from ``set_sizes`` (1 when none fits the memory).
    """
    sizes = sorted({int(k) for k in set_sizes if 1 <= int(k) <= len(memory)}) or [1]
    real = coherence(memory, set_sizes=sizes, seed=seed, action_weight=action_weight)
    fractions = memory.utility_fractions()
    chance = incoherent_analytic(fractions["positive"], fractions["null"], fractions["negative"], sizes)
    deficits = [1.0 - r / c if c > 0 else 0.0 for r, c in zip(real["negative"], chance["negative"])]
    return sizes[max(range(len(sizes)), key=lambda i: (deficits[i], -sizes[i]))]


class VariantLazyQPolicy(LazyQPolicy):
    """Lazy Q-learning with the paper's fixed choices made options (module docstring).

    Args:
        memory, matcher, aggregator, n_candidates, action_weight, situation_dim, fused, seed:
            as :class:`~lazyq_torch.policies.lazy_q.LazyQPolicy` (with ``candidates="grid"``,
            ``n_candidates`` is the grid size and is ignored).
        set_size: k >= 1 (with ``set_size_rule="coherence"``, replaced by the chosen k).
        utility: ``"sign"`` or ``"count"``.
        discount: gamma in [0, 1) of the value over the memory's transitions.
        n_sweeps: value-iteration sweeps (0 keeps the utility; needs >= 1 when discount > 0).
        candidates: ``"memory"`` or ``"grid"``.
        grid_rotations, grid_forwards: the action grid (:func:`action_grid`).
        secondary: ``"nearest"`` or ``"mean"``.
        baseline: ``"none"`` or ``"situation"`` (advantage over the situation's mean value).
        baseline_size: entries of the situation neighbourhood that ``baseline`` averages.
        aggregation: ``"min"``, ``"mean"``, ``"max"`` or None (use ``aggregator``).
        set_size_rule: ``"fixed"`` or ``"coherence"`` (:func:`coherent_set_size`).
        coherence_set_sizes: the k values ``set_size_rule="coherence"`` compares.
        ring_smoothing: sigma in sectors of :func:`smooth_rings` (0: raw situations).
        n_sectors: sectors per ring for ``ring_smoothing`` (None: the memory's metadata, else 16).

    ``act(situations (..., D)) -> actions (..., 2)``; ``decide(queries (B, D)) -> (actions (B, 2),
    bounds (B, K))`` with K the number of candidates.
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
    ) -> None:
        if utility not in UTILITIES:
            raise ValueError(f"utility must be one of {UTILITIES}, got {utility!r}")
        if candidates not in CANDIDATES:
            raise ValueError(f"candidates must be one of {CANDIDATES}, got {candidates!r}")
        if baseline not in BASELINES:
            raise ValueError(f"baseline must be one of {BASELINES}, got {baseline!r}")
        if isinstance(baseline_size, bool) or int(baseline_size) != baseline_size or baseline_size < 1:
            raise ValueError(f"baseline_size must be an integer >= 1, got {baseline_size!r}")
        if secondary not in SECONDARIES:
            raise ValueError(f"secondary must be one of {SECONDARIES}, got {secondary!r}")
        if not (0.0 <= float(discount) < 1.0):
            raise ValueError(f"discount must be in [0, 1), got {discount}")
        if isinstance(n_sweeps, bool) or int(n_sweeps) != n_sweeps or n_sweeps < 0:
            raise ValueError(f"n_sweeps must be an integer >= 0, got {n_sweeps!r}")
        if float(discount) > 0 and int(n_sweeps) == 0:
            raise ValueError("discount > 0 needs n_sweeps >= 1 (the value is computed by sweeps)")
        if utility == "count" and isinstance(memory, LazyMemory) and memory.counts is None:
            raise ValueError("utility='count' needs a memory with counts")
        if set_size_rule not in SET_SIZE_RULES:
            raise ValueError(f"set_size_rule must be one of {SET_SIZE_RULES}, got {set_size_rule!r}")
        if aggregation is not None:
            aggregator = Aggregator(aggregation)
        if not (float(ring_smoothing) >= 0.0):
            raise ValueError(f"ring_smoothing must be >= 0 (sectors), got {ring_smoothing}")
        self.ring_smoothing = float(ring_smoothing)
        self.n_sectors = None
        if self.ring_smoothing > 0 and isinstance(memory, LazyMemory):
            self.n_sectors = int(n_sectors or memory.n_sectors or 16)
            memory = memory._replace(
                situations=smooth_rings(memory.situations, self.ring_smoothing, self.n_sectors),
                next_situations=smooth_rings(memory.next_situations, self.ring_smoothing, self.n_sectors))
        if set_size_rule == "coherence" and isinstance(memory, LazyMemory) and len(memory):
            dims = memory if situation_dim is None else memory.select_dims(int(situation_dim))
            set_size = coherent_set_size(dims, coherence_set_sizes, action_weight, seed)
        super().__init__(memory, matcher=matcher, aggregator=aggregator, n_candidates=n_candidates,
                         set_size=set_size, action_weight=action_weight, situation_dim=situation_dim,
                         fused=fused, seed=seed)
        self.set_size_rule = set_size_rule
        self.utility, self.discount, self.n_sweeps = utility, float(discount), int(n_sweeps)
        self.candidates, self.secondary = candidates, secondary
        self.baseline, self.baseline_size = baseline, int(baseline_size)
        self.grid_rotations, self.grid_forwards = int(grid_rotations), int(grid_forwards)
        if candidates == "grid":
            action_grid(self.grid_rotations, self.grid_forwards)  # validates the grid size
        self._variant_device: Optional[torch.device] = None
        self._values: Optional[torch.Tensor] = None
        self._tie_generator: Optional[torch.Generator] = None

    def __repr__(self) -> str:
        return (
            f"VariantLazyQPolicy(N={len(self.memory)}, D={self.memory.dim}, utility={self.utility}, "
            f"discount={self.discount}, candidates={self.candidates}, secondary={self.secondary}, "
            f"n_candidates={self.n_candidates}, set_size={self.set_size}, action_weight={self.action_weight}, "
            f"aggregator={self.aggregator.name}, baseline={self.baseline}, ring_smoothing={self.ring_smoothing})"
        )

    # ------------------------------------------------------------------ set-up
    def _prepare_variant(self, device: torch.device) -> None:
        """Matchers, the action grid and the per-entry values on ``device`` (once per device)."""
        if self._variant_device == device:
            return
        self.memory = self.memory.to(device)
        self._situations_index = self._make_matcher(10)
        self._keys_index = self._make_matcher(11)  # only its tie rule and generator: distances are fused
        self._situations_index.add(self.memory.situations)
        self._grid = action_grid(self.grid_rotations, self.grid_forwards, device)
        proposed = self._grid if self.candidates == "grid" else self.memory.actions
        # w |a - a_i|_1 of every action a candidate can propose (A, N), the action part of a key
        # distance, when the table is small (a grid, or N up to ~4,000); else computed per search.
        # The re-search of tied rows uses the same cdist of the same weighted actions, so both
        # give bit-equal distances (the tie rule compares them exactly).
        self._weighted_actions_variant = self.action_weight * self.memory.actions
        self._action_distances = None
        if proposed.shape[0] * len(self.memory) <= _ACTION_TABLE_ELEMENTS:
            self._action_distances = torch.cdist(self.action_weight * proposed, self._weighted_actions_variant, p=1.0)
        self._tie_generator = torch.Generator(device=device).manual_seed(self.seed + 12)
        self._variant_device = device
        self._values = self._base_utility().to(device)
        if self.n_sweeps > 0:
            self._values = self.value_iteration(self._values)
        if self.baseline == "situation":
            self._values = self._values - self.situation_baseline(self._values)

    def _base_utility(self) -> torch.Tensor:
        """u (N,) float32: the team reward's sign (paper) or the team count after the step."""
        if self.utility == "count":
            return self.memory.counts.to(torch.float32)
        return self.memory.utilities.to(torch.float32)

    @property
    def values(self) -> torch.Tensor:
        """(N,) the value of each memory entry that the similar sets gather (u, or Q after sweeps)."""
        self._prepare_variant(self.memory.device)
        return self._values

    def value_iteration(self, utilities: torch.Tensor) -> torch.Tensor:
        """Q over the memory's own transitions (Dyna-style, paper section 5).

        ``Q_0 = u``; ``n_sweeps`` times ``Q(j) = u_j + discount * V(s'_j)`` with V the decision
        rule's best aggregated bound at ``s'_j``. The candidates and similar sets of the N next
        situations are searched once, so each sweep is a gather (N, K, k) and two reductions.

        Args:
            utilities: (N,) float32.

        Returns:
            (N,) float32.
        """
        _, similar, valid, valid_candidate = self._structure(self.memory.next_situations)
        values = utilities
        for _ in range(self.n_sweeps):
            bounds = self._bounds(values, similar, valid, valid_candidate)
            best = bounds.amax(dim=1)
            values = utilities + self.discount * torch.where(torch.isfinite(best), best, torch.zeros_like(best))
        return values

    def situation_baseline(self, values: torch.Tensor) -> torch.Tensor:
        """V(s_j) (N,): the mean value of the ``baseline_size`` entries nearest to s_j by situation.

        Subtracting it turns a value into an advantage: what the action added, whatever the
        situation was worth. Without it a count-like value mostly says how many targets were
        around the similar entries, not what their actions did.
        """
        _, neighbours = self._situations_index.search(self.memory.situations, min(self.baseline_size, len(values)))
        valid = neighbours >= 0
        gathered = values[neighbours.clamp_min(0)].masked_fill(~valid, 0.0)
        return gathered.sum(1) / valid.sum(1).clamp_min(1)

    # ------------------------------------------------------------------ decision
    def _structure(self, queries: torch.Tensor):
        """Candidate actions (B, K, 2), similar sets (B, K, k), their validity, candidate validity."""
        B = queries.shape[0]
        if self.candidates == "grid":
            K = self._grid.shape[0]
            # Random order per query, so that ties among grid actions are broken at random.
            action_ids = torch.rand(B, K, generator=self._tie_generator, device=queries.device).argsort(dim=1)
            candidate_actions = self._grid[action_ids]
            valid_candidate = torch.ones(B, K, dtype=torch.bool, device=queries.device)
        else:
            K = self.n_candidates
            _, candidates = self._situations_index.search(queries, K)  # nearest first, random among ties
            valid_candidate = candidates >= 0
            action_ids = candidates.clamp_min(0)
            candidate_actions = self.memory.actions[action_ids]
        similar = self._similar_sets(queries, candidate_actions, action_ids)
        return candidate_actions, similar, similar >= 0, valid_candidate

    def _similar_sets(self, queries: torch.Tensor, candidate_actions: torch.Tensor,
                      action_ids: torch.Tensor) -> torch.Tensor:
        """(B, K, k) nearest entries to the keys ``[s, w a_c]``, with the key matcher's tie rule.

        ``|[s, w a_c] - [s_i, w a_i]|_1 = |s - s_i|_1 + w |a_c - a_i|_1``: the situation part is
        computed once per robot and shared by its K candidates, the action part is a row of the
        precomputed (A, N) action distances (A = N stored actions, or the grid; computed per block
        when that table would be large), so a search is one (B, N) distance, a gather and a top-k
        (blocks of ~64 MB).
        """
        B, K, _ = candidate_actions.shape
        k, d = self.set_size, queries.shape[1]
        situations = self.memory.situations
        N = situations.shape[0]
        flat = torch.cat((queries[:, None, :].expand(B, K, -1), self.action_weight * candidate_actions), dim=-1)
        flat = flat.reshape(B * K, -1)
        flat_ids = action_ids.reshape(B * K)
        rows_per_block = max(1, (64 * 2**20) // (4 * K * N))

        weighted = self._weighted_actions_variant

        def raw_search(rows: torch.Tensor, width: int) -> tuple[torch.Tensor, torch.Tensor]:
            if rows is not flat:  # a re-search of tied rows: plain L1 over the keys
                total = torch.cdist(rows[:, :d], situations, p=1.0) + torch.cdist(rows[:, d:], weighted, p=1.0)
                return torch.topk(total, width, dim=1, largest=False, sorted=True)
            out_d, out_i = [], []
            for start in range(0, B, rows_per_block):
                stop = min(B, start + rows_per_block)
                situation_part = torch.cdist(queries[start:stop], situations, p=1.0)  # (b, N)
                if self._action_distances is not None:
                    action_part = self._action_distances[flat_ids[start * K:stop * K]]  # (b K, N)
                else:
                    action_part = torch.cdist(flat[start * K:stop * K, d:], weighted, p=1.0)
                total = (action_part.view(stop - start, K, N) + situation_part[:, None, :]).view(-1, N)
                values, indices = torch.topk(total, width, dim=1, largest=False, sorted=True)
                out_d.append(values)
                out_i.append(indices)
            return torch.cat(out_d), torch.cat(out_i)

        _, similar = search_with_ties(raw_search, flat, k, N, tie_break=self._keys_index.tie_break,
                                      generator=self._keys_index.generator)
        return similar.reshape(B, K, k)

    def _bounds(self, values, similar, valid, valid_candidate) -> torch.Tensor:
        bounds = self.aggregator(values[similar.clamp_min(0)], valid)
        return torch.where(valid_candidate, bounds, torch.full_like(bounds, float("-inf")))

    @torch.no_grad()
    def decide(self, queries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The decision rule for a flat batch.

        Args:
            queries: (B, D) situations.

        Returns:
            actions (B, 2) and the bounds (B, K) of the candidates (``-inf`` for padding).
        """
        self._prepare_variant(queries.device)
        if self.ring_smoothing > 0:
            queries = smooth_rings(queries, self.ring_smoothing, self.n_sectors)
        candidate_actions, similar, valid, valid_candidate = self._structure(queries)
        bounds = self._bounds(self._values, similar, valid, valid_candidate)
        score = bounds
        if self.secondary == "mean":
            means = self._values[similar.clamp_min(0)].masked_fill(~valid, 0.0).sum(-1) / valid.sum(-1).clamp_min(1)
            best_bound = bounds.amax(dim=1, keepdim=True)
            # Lexicographic: only the candidates at the best bound compete on the mean.
            score = torch.where(bounds == best_bound, means, torch.full_like(means, float("-inf")))
        best = score.argmax(dim=1)  # first maximum: the nearest candidate among ties
        chosen = candidate_actions[torch.arange(queries.shape[0], device=queries.device), best]
        return chosen, bounds
