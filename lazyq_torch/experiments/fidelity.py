"""A reproduction map of the paper's open choices (issue 17; docs/fidelity.md).

One job measures one *reading* of the paper: a value for every choice the paper leaves open
(``experiment.choices``: exploration arena, static or moving targets while exploring, number of
exploration targets, the random policy's rotation range, K, k, the action weight, the sensor
encoding, the Fig. 11 team arena), changed by the reading's entry of ``experiment.readings``.
For that reading it measures every claim of the README's "What reproduces" table (:data:`CLAIMS`)
with a 95% interval and a verdict (:func:`verdict`), in four parts:

- ``fig9``: lazy Q against random, center-of-gravity and A-CMOMMT on the paper's Fig. 9 setting.
  Run r has its own memory and world r, which every policy shares (paired worlds); the claims
  are differences over runs (t-interval), the spread claim a difference of standard deviations
  (paired bootstrap).
- ``fig3``: coherence of independent 10,000-entry memories, real minus incoherent, and their
  p+/p0/p- against the paper's (t-interval over memories).
- ``fig4``: the coherence gain at the paper's memory sizes (10,000..200,000 entries), each size
  its own exploration (its own world and robot, not a prefix of another), replicated; the claim
  is the least-squares slope of the gain against log10(size) (t-interval of the slope).
- ``fig11``: cooperative (32-d, team memory, pessimistic) minus collective (16-d, single-robot
  memory, k = 1) lazy Q on a reduced grid; run r has its own pair of memories and the same worlds
  for both learners; the claim is the grid mean, its interval over runs.

A job writes ``claims.csv`` (one row per claim), ``reading.json`` (the reading's choices and
which parts ran), the tidy tables of each part and ``memories.csv``. :func:`gather` turns the
jobs of a sweep into ``results.csv`` (claim x reading -> value, interval, verdict),
``summary.md``, ``fidelity_map.png`` and one ``claim_<name>.png`` per claim; the multirun's end
calls it (:class:`GatherTable`, a Hydra callback), and so does
``python -m lazyq_torch.experiments.fidelity SWEEP_DIR [OUT_DIR]``.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Optional, Sequence

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

from lazyq_torch.coherence import PAPER_FRACTIONS, coherence
from lazyq_torch.config import fail
from lazyq_torch.experiments.common import Context, build_sim, format_table, read_csv, save_figure, write_csv, _pyplot
from lazyq_torch.experiments.lazy import lazy_policy, record_memory
from lazyq_torch.experiments.policies import make_policy
from lazyq_torch.experiments.runner import rollout
from lazyq_torch.files import write_text
from lazyq_torch.lazy.transforms import encode_situations
from lazyq_torch.memory import LazyMemory, explore
from lazyq_torch.policies.base import Policy
from lazyq_torch.stats import mean_std_ci, t_critical_95

PARTS = ("fig9", "fig3", "fig4", "fig11")

#: The choices each part uses: a reading that changes none of them leaves the part's claims as
#: they are in ``base`` (``experiment.skip_unaffected``).
PART_CHOICES = {
    "fig9": {"explore_arena_radius", "explore_static_targets", "n_targets_min", "n_targets_max", "max_rotation",
             "n_candidates", "set_size", "action_weight", "sensor_encoding"},
    "fig3": {"explore_arena_radius", "explore_static_targets", "n_targets_min", "n_targets_max", "max_rotation",
             "action_weight", "sensor_encoding"},
    "fig11": {"team_arena_radius", "max_rotation", "n_candidates", "set_size", "action_weight", "sensor_encoding"},
}
PART_CHOICES["fig4"] = PART_CHOICES["fig3"]

DIRECTIONS = ("greater", "less", "equal")
VERDICTS = ("yes", "no", "unresolved")


@dataclass(frozen=True)
class Claim:
    """One claim of the paper, as a quantity whose sign (or zero) the paper asserts.

    Attributes:
        name: identifier (a column of the tables, the figure's file name).
        figure: the paper's figure.
        part: the part of the experiment that measures it.
        direction: what the paper says of the quantity: ``greater`` (> 0), ``less`` (< 0) or
            ``equal`` (= 0).
        quantity: what is measured, in words.
        paper: the paper's own words.
    """

    name: str
    figure: str
    part: str
    direction: str
    quantity: str
    paper: str


CLAIMS: tuple[Claim, ...] = (
    Claim("lazy_vs_random", "Fig. 9", "fig9", "greater",
          "lazy Q (largest memory) - random, paired worlds",
          "there is an important performance gain associated with the lazy Q-learning over a purely random "
          "selection policy"),
    Claim("lazy_vs_center_of_gravity", "Fig. 9", "fig9", "greater",
          "lazy Q (largest memory) - center-of-gravity, paired worlds",
          "lazy Q-learning performs better than the user-defined non-cooperative policy"),
    Claim("acmommt_vs_lazy", "Fig. 9", "fig9", "greater",
          "A-CMOMMT - lazy Q (largest memory), paired worlds",
          "the lazy Q-learned behavior performance cannot reach the level of the A-CMOMMT performance"),
    Claim("memory_size_mean", "Fig. 9", "fig9", "greater",
          "lazy Q: largest - smallest memory (prefixes of one exploration per run), paired",
          "As to decide what memory size fits better for a given application, we are only able to point out "
          "that the larger the better"),
    Claim("memory_size_spread", "Fig. 9", "fig9", "less",
          "std of lazy Q over runs: largest - smallest memory (paired bootstrap)",
          "a larger size of the lazy memory implies a smaller standard deviation"),
    Claim("awareness", "Fig. 8", "fig9", "greater",
          "A-CMOMMT - center-of-gravity on the Fig. 9 setting, paired (a spot check of Fig. 8; no open choice "
          "enters it)",
          "taking into account the other robots improves the overall performance of the team"),
    Claim("null_region", "Fig. 3", "fig3", "greater",
          "null sets at k = 10: memory - incoherent (over memories)",
          "null rewards lead to null rewards in similar situations"),
    Claim("negative_region", "Fig. 3", "fig3", "less",
          "negative sets at k = 10: memory - incoherent (over memories)",
          "negative rewards tend to be associated with similar situations"),
    Claim("positives_incoherent", "Fig. 3", "fig3", "equal",
          "positive sets at k = positive_set_size: memory - incoherent (over memories)",
          "the measured values ... are identical to the incoherent memory ones for the positive rewards"),
    Claim("gain_with_k", "Fig. 4", "fig3", "greater",
          "null gain (memory - incoherent) at k = 10 minus at k = 2 (over memories)",
          "gain is directly proportional ... to the size of the set of similar situations"),
    Claim("null_gain_with_size", "Fig. 4", "fig4", "greater",
          "slope of the null gain at k = set_size per tenfold memory size (independent explorations)",
          "gain is directly proportional to the size of the memory"),
    Claim("negative_gain_with_size", "Fig. 4", "fig4", "less",
          "slope of the negative gain (memory - incoherent, < 0) at k = set_size per tenfold memory size",
          "gain is directly proportional to the size of the memory ... (c) Negative rewards are less numerous"),
    Claim("p_positive", "Sec. 4", "fig3", "equal", "p+ of a 10,000-entry memory - the paper's 0.210",
          "r+(1) = 0.210"),
    Claim("p_null", "Sec. 4", "fig3", "equal", "p0 of a 10,000-entry memory - the paper's 0.578",
          "r0(1) = 0.578"),
    Claim("p_negative", "Sec. 4", "fig3", "equal", "p- of a 10,000-entry memory - the paper's 0.212",
          "r-(1) = 0.212"),
    Claim("cooperative_vs_collective", "Fig. 11", "fig11", "greater",
          "cooperative (32-d, pessimistic) - collective (16-d) lazy Q, mean over the grid, paired worlds",
          "the results show that this algorithm accounts for increased performance of the group of robots vs. "
          "a non-cooperative group"),
)
CLAIMS_BY_NAME = {claim.name: claim for claim in CLAIMS}
#: Claims that no open choice enters (measured in the ``base`` job only).
READING_INDEPENDENT = frozenset({"awareness"})


# ---------------------------------------------------------------------------------- statistics
def verdict(low: float, high: float, direction: str) -> str:
    """Does a 95% interval [low, high] reproduce the paper's claim about the quantity's sign?

    ``greater``: "yes" when the whole interval is above 0, "no" when it is below, else
    "unresolved"; ``less`` the mirror image; ``equal`` (the paper says there is no difference):
    "yes" when the interval contains 0, else "no". An interval that could not be computed
    (NaN: fewer than two samples) is "unresolved".
    """
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    if not (math.isfinite(low) and math.isfinite(high)):
        return "unresolved"
    if low > high:
        raise ValueError(f"interval [{low}, {high}] has low > high")
    if direction == "equal":
        return "yes" if low <= 0.0 <= high else "no"
    if direction == "less":
        low, high = -high, -low
    return "yes" if low > 0.0 else "no" if high < 0.0 else "unresolved"


def t_interval(values: Sequence[float]) -> tuple[float, float, float, int]:
    """(mean, low, high, n): the mean and its 95% Student-t interval."""
    stats = mean_std_ci([float(v) for v in values])
    return stats["mean"], stats["mean"] - stats["ci95"], stats["mean"] + stats["ci95"], stats["n"]


def slope_interval(x: Sequence[float], y: Sequence[float]) -> tuple[float, float, float, int]:
    """(slope, low, high, n): the least-squares slope of y on x and its 95% t-interval (n - 2 dof)."""
    n = len(x)
    if n != len(y):
        raise ValueError(f"x and y must have the same length, got {n} and {len(y)}")
    if n < 2:
        return float("nan"), float("nan"), float("nan"), n
    mx, my = sum(x) / n, sum(y) / n
    sxx = sum((a - mx) ** 2 for a in x)
    if sxx == 0:
        raise ValueError("slope_interval needs at least two different x values")
    slope = sum((a - mx) * (b - my) for a, b in zip(x, y)) / sxx
    if n < 3:
        return slope, float("nan"), float("nan"), n
    residual = sum((b - my - slope * (a - mx)) ** 2 for a, b in zip(x, y))
    half = t_critical_95(n - 2) * math.sqrt(residual / (n - 2) / sxx)
    return slope, slope - half, slope + half, n


def bootstrap_std_difference(first: Sequence[float], second: Sequence[float], n_bootstrap: int,
                             seed: int) -> tuple[float, float, float, int]:
    """(std(second) - std(first), low, high, n): a paired percentile bootstrap over runs.

    Run i gives ``first[i]`` and ``second[i]`` (e.g. one memory's smallest and largest prefix on one
    world); resampling runs keeps the pairs.
    """
    a = torch.tensor([float(v) for v in first], dtype=torch.float64)
    b = torch.tensor([float(v) for v in second], dtype=torch.float64)
    n = a.numel()
    if n != b.numel():
        raise ValueError(f"first and second must have the same length, got {n} and {b.numel()}")
    if n < 2:
        return float("nan"), float("nan"), float("nan"), n
    value = float(b.std() - a.std())
    generator = torch.Generator().manual_seed(int(seed))
    index = torch.randint(0, n, (int(n_bootstrap), n), generator=generator)
    draws = b[index].std(dim=1) - a[index].std(dim=1)
    low, high = torch.quantile(draws, torch.tensor([0.025, 0.975], dtype=torch.float64)).tolist()
    return value, low, high, n


def measurement(claim: str, reading: str, value: float, low: float, high: float, n: int, **detail: Any) -> dict:
    """One row of ``claims.csv``: the claim's value, interval and verdict under one reading."""
    spec = CLAIMS_BY_NAME[claim]
    return {"claim": claim, "figure": spec.figure, "reading": reading, "value": float(value), "low": float(low),
            "high": float(high), "n": int(n), "direction": spec.direction,
            "verdict": verdict(float(low), float(high), spec.direction),
            "detail": "; ".join(f"{k}={_short(v)}" for k, v in detail.items())}


def _short(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


# ---------------------------------------------------------------------------------- the reading
def reading_choices(exp: DictConfig) -> tuple[dict, dict]:
    """(base choices, this job's choices): ``experiment.choices``, then the reading's changes."""
    readings = exp.readings
    name = str(exp.reading)
    if name not in readings:
        fail("experiment.reading", name, "one of " + ", ".join(map(str, readings.keys())))
    base = OmegaConf.to_container(exp.choices, resolve=True)
    for reading, changes in readings.items():
        unknown = set(changes or {}) - set(base)
        if unknown:
            fail(f"experiment.readings.{reading}", sorted(unknown)[0], "a key of experiment.choices: " +
                 ", ".join(base))
    changes = readings[name]
    choices = {**base, **(OmegaConf.to_container(changes, resolve=True) if changes is not None else {})}
    return base, choices


def planned_parts(exp: DictConfig, base: dict, choices: dict) -> tuple[list[str], dict[str, str]]:
    """(parts to run, {skipped part: why}) for this job."""
    parts = [str(p) for p in exp.parts]
    for part in parts:
        if part not in PARTS:
            fail("experiment.parts", part, "a list of " + ", ".join(PARTS))
    fig4_readings = exp.fig4.readings
    if isinstance(fig4_readings, str):
        if fig4_readings != "all":
            fail("experiment.fig4.readings", fig4_readings, '"all" or a list of keys of experiment.readings')
    else:
        for name in fig4_readings:
            if name not in exp.readings:
                fail("experiment.fig4.readings", name, "keys of experiment.readings")
    changed = {key for key in choices if choices[key] != base[key]}
    reading = str(exp.reading)
    run, skipped = [], {}
    for part in parts:
        if part == "fig4" and fig4_readings != "all" and reading not in fig4_readings:
            skipped[part] = "not in experiment.fig4.readings"
        elif reading != "base" and bool(exp.skip_unaffected) and not changed & PART_CHOICES[part]:
            skipped[part] = "not affected by this reading's choices"
        else:
            run.append(part)
    return run, skipped


def _node(node: DictConfig, **changes: Any) -> DictConfig:
    """A plain (non-struct) copy of a config node with some values changed."""
    copy = OmegaConf.create(OmegaConf.to_container(node, resolve=True))
    for key, value in changes.items():
        OmegaConf.update(copy, key, value, force_add=True)
    return copy


def single_robot_node(ctx: Context, choices: dict) -> DictConfig:
    """The Fig. 9 / Fig. 3 memory node (``memory``) under this reading."""
    return _node(ctx.cfg.memory, **{
        "sim.arena_radius": float(choices["explore_arena_radius"]),
        "sim.static_targets": bool(choices["explore_static_targets"]),
        "n_targets_min": int(choices["n_targets_min"]), "n_targets_max": int(choices["n_targets_max"]),
        "policy.max_rotation": float(choices["max_rotation"])})


def lazy_node(ctx: Context, choices: dict, **changes: Any) -> DictConfig:
    """The lazy-Q policy node (``policy``) with this reading's K, k and w (then ``changes``)."""
    values = {"n_candidates": int(choices["n_candidates"]), "set_size": int(choices["set_size"]),
              "action_weight": float(choices["action_weight"])}
    return _node(ctx.cfg.policy, **{**values, **changes})


class EncodedPolicy(Policy):
    """A policy that sees its situations through a sensor encoding (its memory encoded alike)."""

    def __init__(self, policy: Policy, encoding: str) -> None:
        self.policy, self.encoding = policy, encoding

    def __repr__(self) -> str:
        return f"EncodedPolicy({self.policy!r}, encoding={self.encoding})"

    def reset(self) -> None:
        self.policy.reset()

    def act(self, situations: torch.Tensor, sim=None) -> torch.Tensor:
        """Args: situations (..., D) proximities. Returns: actions (..., 2)."""
        return self.policy.act(encode_situations(situations, self.encoding), sim)


def encode_memory(memory: LazyMemory, encoding: str) -> LazyMemory:
    """The memory's situations and next situations under ``encoding`` (utilities, actions kept)."""
    if encoding == "proximity":
        return memory
    return memory._replace(situations=encode_situations(memory.situations, encoding),
                           next_situations=encode_situations(memory.next_situations, encoding),
                           metadata={**memory.metadata, "sensor_encoding": encoding})


def encoded_lazy_policy(ctx: Context, node: DictConfig, memory: LazyMemory, encoding: str) -> Policy:
    policy = lazy_policy(ctx, node, memory=encode_memory(memory, encoding))
    return policy if encoding == "proximity" else EncodedPolicy(policy, encoding)


def explore_batch(ctx: Context, node: DictConfig, seeds: Sequence[int],
                  n_entries: Optional[int] = None) -> list[LazyMemory]:
    """One independent exploration per seed, batched in the simulator's E dimension.

    Memory i explores among ``n_targets`` drawn from ``seeds[i]`` exactly as
    :func:`~lazyq_torch.experiments.lazy.explore_memory` draws it; memories with the same number
    of targets run as the environments of one simulator (seeded by the first seed of the group),
    each its own world and robots. A group of one is ``explore_memory(seed)`` exactly.

    Returns:
        one LazyMemory per seed, in order: ``node.n_steps`` steps of its robots, or exactly
        ``n_entries`` entries.
    """
    from hydra.utils import instantiate

    low, high = int(node.n_targets_min), int(node.n_targets_max)
    groups: dict[int, list[int]] = {}
    for i, seed in enumerate(seeds):
        generator = torch.Generator().manual_seed(int(seed))
        groups.setdefault(int(torch.randint(low, high + 1, (1,), generator=generator)), []).append(i)
    sim_config = OmegaConf.to_container(node.sim, resolve=True)
    memories: list[Optional[LazyMemory]] = [None] * len(seeds)
    for n_targets, members in groups.items():
        sim = build_sim(ctx, **{**sim_config, "n_envs": len(members)}, n_targets=n_targets,
                        seed=int(seeds[members[0]]))
        n_envs, n_robots = sim.n_envs, sim.n_robots
        n_steps = int(node.n_steps) if n_entries is None else -(-int(n_entries) // n_robots)
        batch = explore(sim, instantiate(node.policy), n_steps, progress=ctx.progress)
        steps = torch.arange(n_steps, device=batch.device)[:, None]
        robots = torch.arange(n_robots, device=batch.device)[None, :]
        for env, i in enumerate(members):
            memory = batch[((steps * n_envs + env) * n_robots + robots).reshape(-1)]
            exploration = {**memory.metadata["exploration"], "n_envs": 1, "batch_env": env}
            memory = memory._replace(metadata={**memory.metadata, "exploration": exploration})
            memories[i] = memory if n_entries is None else memory.truncate(int(n_entries))
    return memories  # type: ignore[return-value]


# ---------------------------------------------------------------------------------- the parts
def part_fig9(ctx: Context, reading: str, choices: dict) -> list[dict]:
    exp, seed = ctx.exp, int(ctx.cfg.seed)
    spec = exp.fig9
    sizes = sorted(int(s) for s in spec.memory_sizes)
    n_runs, n_steps = int(spec.n_runs), int(spec.n_steps)
    world = {"n_robots": int(spec.n_robots), "n_targets": int(spec.n_targets), "arena_radius": float(spec.arena_radius)}
    encoding = str(choices["sensor_encoding"])
    performance: dict[str, list[float]] = {}
    worlds = build_sim(ctx, n_envs=n_runs, **world)
    for name in ("random", "center_of_gravity", "acmommt"):
        node = exp.policies[name]
        if name == "random":  # the random baseline is the exploration's policy: same rotation range
            node = _node(node, max_rotation=float(choices["max_rotation"]))
        performance[name] = rollout(worlds, make_policy(ctx, node), n_steps, seed=seed).performance.tolist()
    memories = explore_batch(ctx, single_robot_node(ctx, choices), [seed + 1000 + r for r in range(n_runs)],
                             n_entries=max(sizes))
    node = lazy_node(ctx, choices)
    for size in sizes:
        performance[f"lazy_q_{size}"] = []
    for run, memory in enumerate(memories):
        record_memory(ctx, f"fig9_run{run}", memory)
        sim = build_sim(ctx, n_envs=1, env_offset=run, **world)
        for size in sizes:
            policy = encoded_lazy_policy(ctx, node, memory.truncate(size), encoding)
            performance[f"lazy_q_{size}"].append(float(rollout(sim, policy, n_steps, seed=seed).performance[0]))
    write_csv(ctx.out_dir / "fig9_runs.csv", [{"policy": name, "run": run, "performance": value}
                                              for name, values in performance.items()
                                              for run, value in enumerate(values)])
    small, large = performance[f"lazy_q_{sizes[0]}"], performance[f"lazy_q_{sizes[-1]}"]

    def paired(claim: str, first: list[float], second: list[float], **detail: Any) -> dict:
        return measurement(claim, reading, *t_interval([a - b for a, b in zip(first, second)]), **detail)

    rows = [
        paired("lazy_vs_random", large, performance["random"], memory_size=sizes[-1],
               lazy=sum(large) / n_runs, random=sum(performance["random"]) / n_runs),
        paired("lazy_vs_center_of_gravity", large, performance["center_of_gravity"], memory_size=sizes[-1],
               lazy=sum(large) / n_runs, center_of_gravity=sum(performance["center_of_gravity"]) / n_runs),
        paired("acmommt_vs_lazy", performance["acmommt"], large, memory_size=sizes[-1],
               acmommt=sum(performance["acmommt"]) / n_runs),
    ]
    if len(sizes) > 1:
        rows.append(paired("memory_size_mean", large, small, sizes=f"{sizes[0]}->{sizes[-1]}"))
        rows.append(measurement("memory_size_spread", reading,
                                *bootstrap_std_difference(small, large, int(exp.n_bootstrap), seed),
                                std_small=mean_std_ci(small)["std"], std_large=mean_std_ci(large)["std"]))
    if reading == "base":
        rows.append(paired("awareness", performance["acmommt"], performance["center_of_gravity"]))
    return rows


def part_fig3(ctx: Context, reading: str, choices: dict) -> list[dict]:
    from hydra.utils import instantiate

    exp, seed = ctx.exp, int(ctx.cfg.seed)
    spec = exp.fig3
    set_sizes = [int(k) for k in spec.set_sizes]
    k_max, k_positive = max(set_sizes), int(spec.positive_set_size)
    if k_positive not in set_sizes or 2 not in set_sizes:
        fail("experiment.fig3.set_sizes", list(set_sizes), f"a list holding 2 and positive_set_size={k_positive}")
    weight, encoding = float(choices["action_weight"]), str(choices["sensor_encoding"])
    memories = explore_batch(ctx, single_robot_node(ctx, choices),
                             [seed + 2000 + i for i in range(int(spec.n_memories))], n_entries=int(spec.memory_size))
    rows, per_memory = [], []
    for i, memory in enumerate(memories):
        record_memory(ctx, f"fig3_memory{i}", memory)
        memory = encode_memory(memory, encoding)
        real = coherence(memory, set_sizes, matcher=instantiate(ctx.cfg.matcher)(seed=seed + i), seed=seed + i,
                         action_weight=weight)
        incoherent = coherence(memory, set_sizes, incoherent=True, seed=seed + i)
        gain = {c: {k: real[c][j] - incoherent[c][j] for j, k in enumerate(set_sizes)}
                for c in ("positive", "null", "negative")}
        rows.extend({"memory": i, "k": k, "class": c, "real": real[c][j], "incoherent": incoherent[c][j],
                     "difference": gain[c][k]} for j, k in enumerate(set_sizes) for c in gain)
        per_memory.append({"null": gain["null"][k_max], "negative": gain["negative"][k_max],
                           "positive": gain["positive"][k_positive], "with_k": gain["null"][k_max] - gain["null"][2],
                           **{f"p_{c}": v for c, v in memory.utility_fractions().items()}})
    write_csv(ctx.out_dir / "fig3_coherence.csv", rows)

    def over_memories(claim: str, key: str, offset: float = 0.0, **detail: Any) -> dict:
        return measurement(claim, reading, *t_interval([m[key] - offset for m in per_memory]), **detail)

    return [
        over_memories("null_region", "null", k=k_max),
        over_memories("negative_region", "negative", k=k_max),
        over_memories("positives_incoherent", "positive", k=k_positive),
        over_memories("gain_with_k", "with_k", k=f"2->{k_max}"),
        *(over_memories(f"p_{c}", f"p_{c}", PAPER_FRACTIONS[c], paper=PAPER_FRACTIONS[c],
                        ours=sum(m[f"p_{c}"] for m in per_memory) / len(per_memory))
          for c in ("positive", "null", "negative")),
    ]


def part_fig4(ctx: Context, reading: str, choices: dict) -> list[dict]:
    from hydra.utils import instantiate

    exp, seed = ctx.exp, int(ctx.cfg.seed)
    spec = exp.fig4
    sizes = [int(n) for n in spec.memory_sizes]
    if len(set(sizes)) < 2:
        fail("experiment.fig4.memory_sizes", list(sizes), "at least two different sizes")
    k = int(spec.set_size)
    weight, encoding = float(choices["action_weight"]), str(choices["sensor_encoding"])
    node = single_robot_node(ctx, choices)
    rows = []
    for replicate in range(int(spec.n_replicates)):
        # One simulator, one environment per size: every size its own world and robot, all
        # among the replicate's number of targets (drawn from its seed).
        batch = explore_batch(ctx, node, [seed + 3000 + replicate] * len(sizes), n_entries=max(sizes))
        for size, memory in zip(sizes, batch):
            memory = memory.truncate(size)
            record_memory(ctx, f"fig4_replicate{replicate}_{size}", memory)
            memory = encode_memory(memory, encoding)
            real = coherence(memory, [k], matcher=instantiate(ctx.cfg.matcher)(seed=seed + replicate), seed=seed,
                             action_weight=weight)
            incoherent = coherence(memory, [k], incoherent=True, seed=seed + replicate)
            rows.append({"replicate": replicate, "memory_size": size, "k": k,
                         **{f"{c}_real": real[c][0] for c in ("null", "negative")},
                         **{f"{c}_incoherent": incoherent[c][0] for c in ("null", "negative")},
                         "null_gain": real["null"][0] - incoherent["null"][0],
                         "negative_gain": real["negative"][0] - incoherent["negative"][0]})
            ctx.log(f"fig4: replicate {replicate}, {size} entries: null gain {rows[-1]['null_gain']:+.4f}, "
                    f"negative gain {rows[-1]['negative_gain']:+.4f}")
    write_csv(ctx.out_dir / "fig4_coherence.csv", rows)
    x = [math.log10(r["memory_size"]) for r in rows]
    return [measurement(f"{c}_gain_with_size", reading, *slope_interval(x, [r[f"{c}_gain"] for r in rows]), k=k,
                        sizes=f"{min(sizes)}..{max(sizes)}", replicates=int(spec.n_replicates))
            for c in ("null", "negative")]


def part_fig11(ctx: Context, reading: str, choices: dict) -> list[dict]:
    exp, seed = ctx.exp, int(ctx.cfg.seed)
    spec = exp.fig11
    robots, radii = [int(r) for r in spec.robots], [float(a) for a in spec.radii]
    n_runs, n_steps = int(spec.n_runs), int(spec.n_steps)
    encoding = str(choices["sensor_encoding"])
    team = _node(exp.memories.team, **{"sim.arena_radius": float(choices["team_arena_radius"]),
                                       "policy.max_rotation": float(choices["max_rotation"])})
    single = OmegaConf.merge(team, spec.memories.collective)
    memories = {"cooperative": explore_batch(ctx, team, [seed + 4000 + r for r in range(n_runs)]),
                "collective": explore_batch(ctx, single, [seed + 5000 + r for r in range(n_runs)])}
    for learner, batch in memories.items():
        for run, memory in enumerate(batch):
            record_memory(ctx, f"fig11_{learner}_run{run}", memory)
    # The paper: "only the cooperative team uses the distributed version (i.e., the Pessimistic
    # Algorithm)": the collective learner sees the targets ring and takes its nearest entry (k = 1).
    nodes = {"cooperative": lazy_node(ctx, choices, situation_dim=None),
             "collective": lazy_node(ctx, choices, situation_dim=16, set_size=1)}
    radius = torch.tensor(radii, dtype=torch.float32)
    rows = []
    for i, n_robots in enumerate(robots):
        for run in range(n_runs):
            sim = build_sim(ctx, n_envs=len(radii), n_robots=n_robots, n_targets=int(spec.n_targets),
                            arena_radius=radius, env_offset=(i * n_runs + run) * len(radii))
            for learner, node in nodes.items():
                policy = encoded_lazy_policy(ctx, node, memories[learner][run], encoding)
                values = rollout(sim, policy, n_steps, seed=seed).performance.tolist()
                rows.extend({"policy": learner, "n_robots": n_robots, "arena_radius": a, "run": run,
                             "performance": v} for a, v in zip(radii, values))
    write_csv(ctx.out_dir / "fig11_cells.csv", rows)
    perf = {(r["policy"], r["n_robots"], r["arena_radius"], r["run"]): r["performance"] for r in rows}
    cells = [(n, a) for n in robots for a in radii]
    per_run = [sum(perf[("cooperative", n, a, run)] - perf[("collective", n, a, run)] for n, a in cells) / len(cells)
               for run in range(n_runs)]
    cell_gain = [sum(perf[("cooperative", n, a, run)] - perf[("collective", n, a, run)] for run in range(n_runs))
                 / n_runs for n, a in cells]
    return [measurement("cooperative_vs_collective", reading, *t_interval(per_run), cells=len(cells),
                        share_ahead=sum(g > 0 for g in cell_gain) / len(cells), max_cell=max(cell_gain),
                        cooperative=sum(r["performance"] for r in rows if r["policy"] == "cooperative") /
                        (len(rows) / 2))]


PART_RUNNERS = {"fig9": part_fig9, "fig3": part_fig3, "fig4": part_fig4, "fig11": part_fig11}


def run(ctx: Context) -> dict:
    """One reading: every part it affects, ``claims.csv`` and ``reading.json`` in the job directory."""
    exp = ctx.exp
    if ctx.cfg.memory.get("path"):
        fail("memory.path", ctx.cfg.memory.path, "null with experiment=fidelity, which explores the memories of "
             "every reading itself")
    base, choices = reading_choices(exp)
    parts, skipped = planned_parts(exp, base, choices)
    reading = str(exp.reading)
    changed = {key: value for key, value in choices.items() if value != base[key]}
    ctx.log(f"fidelity: reading {reading} ({', '.join(f'{k}={v}' for k, v in changed.items()) or 'the defaults'}); "
            f"parts {', '.join(parts) or 'none'}" + "".join(f"; {p} skipped: {why}" for p, why in skipped.items()))
    rows, seconds = [], {}
    for part in parts:
        start = time.perf_counter()
        rows.extend(PART_RUNNERS[part](ctx, reading, choices))
        seconds[part] = time.perf_counter() - start
        ctx.log(f"fidelity: {part} done in {seconds[part]:.1f} s")
    write_csv(ctx.out_dir / "claims.csv", rows)
    write_text(ctx.out_dir / "reading.json", json.dumps({
        "reading": reading, "changed": changed, "choices": choices, "parts": parts, "skipped": skipped,
        "seconds": seconds}, indent=2, sort_keys=True) + "\n")
    for row in rows:
        ctx.metrics[f"claim/{row['claim']}"] = row["value"]
    ctx.log(format_table(rows, ["claim", "value", "low", "high", "n", "verdict"]))
    if not _in_multirun():  # a single job is its own table; a multirun's is gathered at its end
        gather(ctx.out_dir, ctx.out_dir)
    return {"claims": rows}


def _in_multirun() -> bool:
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN
    except (ImportError, ValueError):
        return False


# ---------------------------------------------------------------------------------- the table
def _number(value: str) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def load_jobs(sweep_dir: Path) -> list[dict]:
    """Every finished fidelity job under ``sweep_dir`` (itself included): its reading and claims."""
    jobs = []
    for claims_path in sorted(Path(sweep_dir).rglob("claims.csv")):
        job_dir = claims_path.parent
        if not (job_dir / "reading.json").exists():
            continue
        info = json.loads((job_dir / "reading.json").read_text())
        claims = [{**row, **{k: _number(row[k]) for k in ("value", "low", "high")}, "n": int(_number(row["n"]))}
                  for row in read_csv(claims_path)]
        jobs.append({**info, "dir": str(job_dir), "claims": claims})
    labels: dict[str, int] = {}
    for job in jobs:  # two jobs of one reading (e.g. a choice swept directly): name them by their changes
        labels[job["reading"]] = labels.get(job["reading"], 0) + 1
    for job in jobs:
        job["label"] = job["reading"]
        if labels[job["reading"]] > 1:
            overrides = ",".join(f"{k}={v}" for k, v in sorted(job["choices"].items()))
            job["label"] = f"{job['reading']}[{Path(job['dir']).name or overrides}]"
    order = {"base": -1}
    for job in jobs:  # the order of experiment.readings in the jobs' config, where Hydra saved it
        saved = Path(job["dir"]) / ".hydra" / "config.yaml"
        if saved.exists():
            readings = OmegaConf.select(OmegaConf.load(saved), "experiment.readings") or {}
            order.update({str(name): i for i, name in enumerate(readings) if str(name) not in order})
            break
    return sorted(jobs, key=lambda job: (order.get(job["reading"], len(order)), job["label"]))


def table(jobs: Sequence[dict]) -> list[dict]:
    """Long table: one row per (claim, reading) that was measured, with the reading's changes."""
    rows = []
    for job in jobs:
        changed = ", ".join(f"{k}={v}" for k, v in sorted(job["changed"].items())) or "(defaults)"
        for row in job["claims"]:
            spec = CLAIMS_BY_NAME[row["claim"]]
            rows.append({"claim": row["claim"], "figure": spec.figure, "reading": job["label"], "changed": changed,
                         "value": row["value"], "low": row["low"], "high": row["high"], "n": row["n"],
                         "direction": spec.direction, "reproduces": verdict(row["low"], row["high"], spec.direction),
                         "detail": row.get("detail", ""), "quantity": spec.quantity})
    return rows


def cell(jobs_by_label: dict, rows_by_key: dict, claim: Claim, label: str) -> str:
    """The verdict matrix's cell: the verdict, or why the reading has none."""
    row = rows_by_key.get((claim.name, label))
    if row is not None:
        return row["reproduces"]
    skipped = jobs_by_label[label]["skipped"].get(claim.part)
    if claim.name in READING_INDEPENDENT or skipped == "not affected by this reading's choices":
        return "= base"
    return "not run"


def summary_markdown(jobs: Sequence[dict], rows: Sequence[dict]) -> str:
    labels = [job["label"] for job in jobs]
    by_label = {job["label"]: job for job in jobs}
    by_key = {(row["claim"], row["reading"]): row for row in rows}
    claims = [c for c in CLAIMS if any(row["claim"] == c.name for row in rows)]
    lines = ["# Reproduction map of the paper's open choices", "",
             f"{len(jobs)} readings x {len(claims)} claims. A value is the quantity named in the claim's row; "
             "[low, high] its 95% interval. Verdict: a claim that a quantity is > 0 (or < 0) reproduces "
             "(**yes**) when the whole interval is on that side of 0, is contradicted (**no**) when it is on "
             "the other side, and is **unresolved** when the interval holds 0; a claim of no difference "
             "(= 0) reproduces when the interval holds 0. \"= base\": the reading changes no choice that the "
             "claim's measurement uses.", "",
             "## Readings", "", "| reading | changes |", "|---|---|"]
    lines += [f"| {job['label']} | {', '.join(f'{k}={v}' for k, v in sorted(job['changed'].items())) or '(defaults)'} |"
              for job in jobs]
    lines += ["", "## Verdicts", "", "| claim | " + " | ".join(labels) + " |",
              "|---|" + "---|" * len(labels)]
    for claim in claims:
        lines.append(f"| {claim.name} ({claim.figure}) | " +
                     " | ".join(cell(by_label, by_key, claim, label) for label in labels) + " |")
    lines += ["", "## Which readings reproduce each claim", ""]
    for claim in claims:
        measured = [row for row in rows if row["claim"] == claim.name]
        groups = {v: [row["reading"] for row in measured if row["reproduces"] == v] for v in VERDICTS}
        lines.append(f"- **{claim.name}** ({claim.figure}: \"{claim.paper}\"): yes under "
                     f"{', '.join(groups['yes']) or 'no reading'}; no under {', '.join(groups['no']) or 'none'}; "
                     f"unresolved under {', '.join(groups['unresolved']) or 'none'}.")
    lines += ["", "## Values", "", "| claim | quantity | reading | value | 95% interval | n | reproduces? | detail |",
              "|---|---|---|---|---|---|---|---|"]
    for claim in claims:
        for row in (r for r in rows if r["claim"] == claim.name):
            lines.append(f"| {claim.name} | {claim.quantity} | {row['reading']} | {row['value']:+.4f} | "
                         f"[{row['low']:+.4f}, {row['high']:+.4f}] | {row['n']} | {row['reproduces']} | "
                         f"{row['detail']} |")
    return "\n".join(lines) + "\n"


VERDICT_COLORS = {"yes": "tab:green", "no": "tab:red", "unresolved": "tab:gray"}


def claim_figure(claim: Claim, rows: Sequence[dict]):
    """Forest plot of one claim: its value and 95% interval under each reading, 0 marked."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 1.5 + 0.3 * len(rows)))
    for i, row in enumerate(rows):
        value, low, high = row["value"], row["low"], row["high"]
        color = VERDICT_COLORS[row["reproduces"]]
        if math.isfinite(low) and math.isfinite(high):
            ax.errorbar(value, i, xerr=[[value - low], [high - value]], fmt="o", color=color, capsize=3, ms=4)
        else:
            ax.plot(value, i, "o", color=color, ms=4)
    ax.axvline(0.0, color="black", lw=0.8)
    ax.set_yticks(range(len(rows)), [row["reading"] for row in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel(claim.quantity, fontsize=8)
    wanted = {"greater": "> 0", "less": "< 0", "equal": "= 0"}[claim.direction]
    ax.set_title(f"{claim.figure} — {claim.name}: the paper says {wanted}", fontsize=9)
    for name, color in VERDICT_COLORS.items():
        ax.plot([], [], "o", color=color, label=f"reproduces: {name}")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def map_figure(jobs: Sequence[dict], rows: Sequence[dict]):
    """The verdict matrix as a picture: claims x readings, coloured by verdict."""
    plt = _pyplot()
    from matplotlib.colors import ListedColormap

    labels = [job["label"] for job in jobs]
    by_label = {job["label"]: job for job in jobs}
    by_key = {(row["claim"], row["reading"]): row for row in rows}
    claims = [c for c in CLAIMS if any(row["claim"] == c.name for row in rows)]
    codes = {"yes": 0, "no": 1, "unresolved": 2, "= base": 3, "not run": 4}
    grid = [[codes[cell(by_label, by_key, claim, label)] for label in labels] for claim in claims]
    fig, ax = plt.subplots(figsize=(max(6.0, 3.2 + 0.55 * len(labels)), 1.8 + 0.36 * len(claims)))
    cmap = ListedColormap(["#4caf50", "#e53935", "#9e9e9e", "#e0e0e0", "#ffffff"])
    ax.imshow(grid, cmap=cmap, vmin=-0.5, vmax=4.5, aspect="auto")
    text = {0: "yes", 1: "no", 2: "?", 3: "=", 4: ""}
    for i, line in enumerate(grid):
        for j, code in enumerate(line):
            ax.text(j, i, text[code], ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(labels)), labels, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(len(claims)), [f"{c.name} ({c.figure})" for c in claims], fontsize=7)
    ax.set_title("Does the claim reproduce under this reading?\nyes / no / ? unresolved (the interval holds 0) / "
                 "= as base (the reading changes nothing it uses)", fontsize=8)
    fig.tight_layout()
    return fig


def gather(sweep_dir: Path, out_dir: Optional[Path] = None) -> list[dict]:
    """Gather the jobs under ``sweep_dir`` into ``out_dir`` (default: the same directory):
    ``results.csv``, ``summary.md``, ``fidelity_map.png`` and ``claim_<name>.png``.

    Returns:
        the rows of ``results.csv``.
    """
    sweep_dir = Path(sweep_dir)
    out_dir = Path(out_dir) if out_dir is not None else sweep_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = load_jobs(sweep_dir)
    if not jobs:
        raise FileNotFoundError(f"no fidelity job (claims.csv and reading.json) under {sweep_dir}")
    rows = table(jobs)
    write_csv(out_dir / "results.csv", rows)
    write_text(out_dir / "summary.md", summary_markdown(jobs, rows))
    save_figure(map_figure(jobs, rows), out_dir / "fidelity_map.png")
    for claim in CLAIMS:
        measured = [row for row in rows if row["claim"] == claim.name]
        if measured:
            save_figure(claim_figure(claim, measured), out_dir / f"claim_{claim.name}.png")
    return rows


try:
    from hydra.experimental.callback import Callback
except ImportError:  # pragma: no cover - Hydra < 1.1
    Callback = object  # type: ignore[misc,assignment]


class GatherTable(Callback):
    """Hydra callback: at the end of a multirun, :func:`gather` its jobs into the sweep directory."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        try:
            rows = gather(sweep_dir)
        except FileNotFoundError as err:  # every job failed: their failed.json say why
            print(f"lazyq: fidelity: {err}", file=sys.stderr)
            return
        counts = {v: sum(row["reproduces"] == v for row in rows) for v in VERDICTS}
        print(f"lazyq: fidelity: {len(rows)} (claim, reading) values in {sweep_dir}/results.csv and summary.md "
              f"({counts['yes']} yes, {counts['no']} no, {counts['unresolved']} unresolved)", flush=True)


def main(argv: Optional[Iterable[str]] = None) -> int:
    """``python -m lazyq_torch.experiments.fidelity SWEEP_DIR [OUT_DIR]``: gather a sweep's table."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m lazyq_torch.experiments.fidelity",
                                     description="Gather the jobs of an experiment=fidelity sweep into one table.")
    parser.add_argument("sweep_dir", type=Path)
    parser.add_argument("out_dir", type=Path, nargs="?")
    args = parser.parse_args(None if argv is None else list(argv))
    try:
        rows = gather(args.sweep_dir, args.out_dir)
    except FileNotFoundError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"{len(rows)} rows -> {(args.out_dir or args.sweep_dir) / 'results.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
