"""The four parts of ``experiment=fidelity`` and the configuration each reading gives them.

A part measures its claims (:mod:`lazyq_torch.experiments.fidelity_claims`) under one reading's
choices and writes its tidy tables into the job directory:

- :func:`part_fig9`: lazy Q against random, center-of-gravity and A-CMOMMT on the paper's Fig. 9
  setting. Run r has its own memory and world r, which every policy shares (paired worlds); the
  claims are differences over runs (t-interval), the spread claim a difference of standard
  deviations (paired bootstrap).
- :func:`part_fig3`: coherence of independent 10,000-entry memories, real minus incoherent, and
  their p+/p0/p- against the paper's (t-interval over memories).
- :func:`part_fig4`: the coherence gain at the paper's memory sizes (10,000..200,000 entries),
  each size its own exploration (its own world and robot, not a prefix of another), replicated;
  the claim is the least-squares slope of the gain against log10(size) (t-interval of the slope).
- :func:`part_fig11`: cooperative (32-d, team memory, pessimistic) minus collective (16-d,
  single-robot memory, k = 1) lazy Q on a reduced grid; run r has its own pair of memories and
  the same worlds for both learners; the claim is the grid mean, its interval over runs.

The reading enters through copies of the config nodes (:func:`single_robot_node`,
:func:`lazy_node`) and, for the sensor encoding, through :func:`encode_memory` and
:class:`EncodedPolicy`.
"""

from __future__ import annotations

import math
from typing import Any, Optional, Sequence

import torch
from omegaconf import DictConfig, OmegaConf

from lazyq_torch.coherence import PAPER_FRACTIONS, coherence
from lazyq_torch.config import fail
from lazyq_torch.experiments.common import Context, build_sim, write_csv
from lazyq_torch.experiments.fidelity_claims import AWARENESS_CHOICES, measurement
from lazyq_torch.experiments.lazy import lazy_policy, record_memory
from lazyq_torch.experiments.policies import make_policy
from lazyq_torch.experiments.runner import rollout
from lazyq_torch.lazy.transforms import encode_situations
from lazyq_torch.memory import LazyMemory, explore
from lazyq_torch.policies.base import Policy
from lazyq_torch.stats import bootstrap_std_difference, mean_std_ci, slope_interval, t_interval


def _node(node: DictConfig, **changes: Any) -> DictConfig:
    """A plain (non-struct) copy of a config node with some values changed."""
    copy = OmegaConf.create(OmegaConf.to_container(node, resolve=True))
    for key, value in changes.items():
        OmegaConf.update(copy, key, value, force_add=True)
    return copy


def target_speed(ctx: Context, choices: dict) -> float:
    """``sim.target_max_speed`` under this reading: ``target_speed_ratio`` x ``sim.robot_max_speed``.

    Rounded to 12 decimals, so that the default ratio 0.75 of robots at 0.1 is the simulator's
    own 0.075 exactly (``0.75 * 0.1`` is 0.07500000000000001 in floating point).
    """
    return round(float(choices["target_speed_ratio"]) * robot_speed(ctx), 12)


def robot_speed(ctx: Context) -> float:
    """``sim.robot_max_speed`` as one number (the speed readings need one speed for every robot)."""
    value = OmegaConf.to_container(ctx.cfg.sim, resolve=True).get("robot_max_speed", 0.1)
    if isinstance(value, (list, tuple)):
        fail("sim.robot_max_speed", value, "one number with experiment=fidelity (target_speed_ratio is relative to it)")
    return float(value)


def single_robot_node(ctx: Context, choices: dict) -> DictConfig:
    """The Fig. 9 / Fig. 3 memory node (``memory``) under this reading."""
    return _node(
        ctx.cfg.memory,
        **{
            "sim.arena_radius": float(choices["explore_arena_radius"]),
            "sim.static_targets": bool(choices["explore_static_targets"]),
            "sim.target_max_speed": target_speed(ctx, choices),
            "n_targets_min": int(choices["n_targets_min"]),
            "n_targets_max": int(choices["n_targets_max"]),
            "policy.max_rotation": float(choices["max_rotation"]),
        },
    )


def baseline_node(ctx: Context, name: str, choices: dict) -> DictConfig:
    """The node of the Fig. 9 baseline ``name`` (a key of ``experiment.policies``) under this reading."""
    node = ctx.exp.policies[name]
    if name == "random":  # the random baseline is the exploration's policy: same rotation range
        return _node(node, max_rotation=float(choices["max_rotation"]))
    if name == "center_of_gravity":
        return _node(node, approach=str(choices["cog_approach"]), wander_p_change=float(choices["cog_wander_p_change"]))
    if name == "acmommt":
        return _node(
            node,
            robot_weight=float(choices["acmommt_robot_weight"]),
            shared_target_weight=float(choices["acmommt_shared_target_weight"]),
        )
    return node


def lazy_node(ctx: Context, choices: dict, **changes: Any) -> DictConfig:
    """The lazy-Q policy node (``policy``) with this reading's K, k and w (then ``changes``)."""
    values = {
        "n_candidates": int(choices["n_candidates"]),
        "set_size": int(choices["set_size"]),
        "action_weight": float(choices["action_weight"]),
    }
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
    return memory._replace(
        situations=encode_situations(memory.situations, encoding),
        next_situations=encode_situations(memory.next_situations, encoding),
        metadata={**memory.metadata, "sensor_encoding": encoding},
    )


def encoded_lazy_policy(ctx: Context, node: DictConfig, memory: LazyMemory, encoding: str) -> Policy:
    policy = lazy_policy(ctx, node, memory=encode_memory(memory, encoding))
    return policy if encoding == "proximity" else EncodedPolicy(policy, encoding)


def explore_batch(
    ctx: Context, node: DictConfig, seeds: Sequence[int], n_entries: Optional[int] = None
) -> list[LazyMemory]:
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
        sim = build_sim(ctx, **{**sim_config, "n_envs": len(members)}, n_targets=n_targets, seed=int(seeds[members[0]]))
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


def part_fig9(ctx: Context, reading: str, choices: dict) -> list[dict]:
    """The Fig. 9 claims; ``awareness`` too under ``base`` and under a reading that changes one of
    the choices it uses (:data:`~lazyq_torch.experiments.fidelity_claims.AWARENESS_CHOICES`)."""
    exp, seed = ctx.exp, int(ctx.cfg.seed)
    spec = exp.fig9
    sizes = sorted(int(s) for s in spec.memory_sizes)
    n_runs, n_steps = int(spec.n_runs), int(spec.n_steps)
    world = {
        "n_robots": int(spec.n_robots),
        "n_targets": int(spec.n_targets),
        "arena_radius": float(spec.arena_radius),
        "target_max_speed": target_speed(ctx, choices),
    }
    encoding = str(choices["sensor_encoding"])
    performance: dict[str, list[float]] = {}
    worlds = build_sim(ctx, n_envs=n_runs, **world)
    for name in ("random", "center_of_gravity", "acmommt"):
        node = baseline_node(ctx, name, choices)
        performance[name] = rollout(worlds, make_policy(ctx, node), n_steps, seed=seed).performance.tolist()
    memories = explore_batch(
        ctx, single_robot_node(ctx, choices), [seed + 1000 + r for r in range(n_runs)], n_entries=max(sizes)
    )
    node = lazy_node(ctx, choices)
    for size in sizes:
        performance[f"lazy_q_{size}"] = []
    for run, memory in enumerate(memories):
        record_memory(ctx, f"fig9_run{run}", memory)
        sim = build_sim(ctx, n_envs=1, env_offset=run, **world)
        for size in sizes:
            policy = encoded_lazy_policy(ctx, node, memory.truncate(size), encoding)
            performance[f"lazy_q_{size}"].append(float(rollout(sim, policy, n_steps, seed=seed).performance[0]))
    write_csv(
        ctx.out_dir / "fig9_runs.csv",
        [
            {"policy": name, "run": run, "performance": value}
            for name, values in performance.items()
            for run, value in enumerate(values)
        ],
    )
    small, large = performance[f"lazy_q_{sizes[0]}"], performance[f"lazy_q_{sizes[-1]}"]

    def paired(claim: str, first: list[float], second: list[float], **detail: Any) -> dict:
        return measurement(claim, reading, *t_interval([a - b for a, b in zip(first, second)]), **detail)

    rows = [
        paired(
            "lazy_vs_random",
            large,
            performance["random"],
            memory_size=sizes[-1],
            lazy=sum(large) / n_runs,
            random=sum(performance["random"]) / n_runs,
        ),
        paired(
            "lazy_vs_center_of_gravity",
            large,
            performance["center_of_gravity"],
            memory_size=sizes[-1],
            lazy=sum(large) / n_runs,
            center_of_gravity=sum(performance["center_of_gravity"]) / n_runs,
        ),
        paired(
            "acmommt_vs_lazy",
            performance["acmommt"],
            large,
            memory_size=sizes[-1],
            acmommt=sum(performance["acmommt"]) / n_runs,
        ),
    ]
    if len(sizes) > 1:
        rows.append(paired("memory_size_mean", large, small, sizes=f"{sizes[0]}->{sizes[-1]}"))
        rows.append(
            measurement(
                "memory_size_spread",
                reading,
                *bootstrap_std_difference(small, large, int(exp.n_bootstrap), seed),
                std_small=mean_std_ci(small)["std"],
                std_large=mean_std_ci(large)["std"],
            )
        )
    base = OmegaConf.to_container(exp.choices, resolve=True)
    if reading == "base" or any(choices[key] != base[key] for key in AWARENESS_CHOICES):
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
    memories = explore_batch(
        ctx,
        single_robot_node(ctx, choices),
        [seed + 2000 + i for i in range(int(spec.n_memories))],
        n_entries=int(spec.memory_size),
    )
    rows, per_memory = [], []
    for i, memory in enumerate(memories):
        record_memory(ctx, f"fig3_memory{i}", memory)
        memory = encode_memory(memory, encoding)
        real = coherence(
            memory, set_sizes, matcher=instantiate(ctx.cfg.matcher)(seed=seed + i), seed=seed + i, action_weight=weight
        )
        incoherent = coherence(memory, set_sizes, incoherent=True, seed=seed + i)
        gain = {
            c: {k: real[c][j] - incoherent[c][j] for j, k in enumerate(set_sizes)}
            for c in ("positive", "null", "negative")
        }
        rows.extend(
            {
                "memory": i,
                "k": k,
                "class": c,
                "real": real[c][j],
                "incoherent": incoherent[c][j],
                "difference": gain[c][k],
            }
            for j, k in enumerate(set_sizes)
            for c in gain
        )
        per_memory.append(
            {
                "null": gain["null"][k_max],
                "negative": gain["negative"][k_max],
                "positive": gain["positive"][k_positive],
                "with_k": gain["null"][k_max] - gain["null"][2],
                **{f"p_{c}": v for c, v in memory.utility_fractions().items()},
            }
        )
    write_csv(ctx.out_dir / "fig3_coherence.csv", rows)

    def over_memories(claim: str, key: str, offset: float = 0.0, **detail: Any) -> dict:
        return measurement(claim, reading, *t_interval([m[key] - offset for m in per_memory]), **detail)

    return [
        over_memories("null_region", "null", k=k_max),
        over_memories("negative_region", "negative", k=k_max),
        over_memories("positives_incoherent", "positive", k=k_positive),
        over_memories("gain_with_k", "with_k", k=f"2->{k_max}"),
        *(
            over_memories(
                f"p_{c}",
                f"p_{c}",
                PAPER_FRACTIONS[c],
                paper=PAPER_FRACTIONS[c],
                ours=sum(m[f"p_{c}"] for m in per_memory) / len(per_memory),
            )
            for c in ("positive", "null", "negative")
        ),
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
            real = coherence(
                memory,
                [k],
                matcher=instantiate(ctx.cfg.matcher)(seed=seed + replicate),
                seed=seed,
                action_weight=weight,
            )
            incoherent = coherence(memory, [k], incoherent=True, seed=seed + replicate)
            rows.append(
                {
                    "replicate": replicate,
                    "memory_size": size,
                    "k": k,
                    **{f"{c}_real": real[c][0] for c in ("null", "negative")},
                    **{f"{c}_incoherent": incoherent[c][0] for c in ("null", "negative")},
                    "null_gain": real["null"][0] - incoherent["null"][0],
                    "negative_gain": real["negative"][0] - incoherent["negative"][0],
                }
            )
            ctx.log(
                f"fig4: replicate {replicate}, {size} entries: null gain {rows[-1]['null_gain']:+.4f}, "
                f"negative gain {rows[-1]['negative_gain']:+.4f}"
            )
    write_csv(ctx.out_dir / "fig4_coherence.csv", rows)
    x = [math.log10(r["memory_size"]) for r in rows]
    return [
        measurement(
            f"{c}_gain_with_size",
            reading,
            *slope_interval(x, [r[f"{c}_gain"] for r in rows]),
            k=k,
            sizes=f"{min(sizes)}..{max(sizes)}",
            replicates=int(spec.n_replicates),
        )
        for c in ("null", "negative")
    ]


def part_fig11(ctx: Context, reading: str, choices: dict) -> list[dict]:
    exp, seed = ctx.exp, int(ctx.cfg.seed)
    spec = exp.fig11
    robots, radii = [int(r) for r in spec.robots], [float(a) for a in spec.radii]
    n_runs, n_steps = int(spec.n_runs), int(spec.n_steps)
    encoding = str(choices["sensor_encoding"])
    speed = target_speed(ctx, choices)
    team = _node(
        exp.memories.team,
        **{
            "sim.arena_radius": float(choices["team_arena_radius"]),
            "sim.target_max_speed": speed,
            "policy.max_rotation": float(choices["max_rotation"]),
        },
    )
    single = OmegaConf.merge(team, spec.memories.collective)
    memories = {
        "cooperative": explore_batch(ctx, team, [seed + 4000 + r for r in range(n_runs)]),
        "collective": explore_batch(ctx, single, [seed + 5000 + r for r in range(n_runs)]),
    }
    for learner, batch in memories.items():
        for run, memory in enumerate(batch):
            record_memory(ctx, f"fig11_{learner}_run{run}", memory)
    # The paper: "only the cooperative team uses the distributed version (i.e., the Pessimistic
    # Algorithm)": the collective learner sees the targets ring and takes its nearest entry (k = 1).
    nodes = {
        "cooperative": lazy_node(ctx, choices, situation_dim=None),
        "collective": lazy_node(ctx, choices, situation_dim=16, set_size=1),
    }
    radius = torch.tensor(radii, dtype=torch.float32)
    rows = []
    for i, n_robots in enumerate(robots):
        for run in range(n_runs):
            sim = build_sim(
                ctx,
                n_envs=len(radii),
                n_robots=n_robots,
                n_targets=int(spec.n_targets),
                arena_radius=radius,
                target_max_speed=speed,
                env_offset=(i * n_runs + run) * len(radii),
            )
            for learner, node in nodes.items():
                policy = encoded_lazy_policy(ctx, node, memories[learner][run], encoding)
                values = rollout(sim, policy, n_steps, seed=seed).performance.tolist()
                rows.extend(
                    {"policy": learner, "n_robots": n_robots, "arena_radius": a, "run": run, "performance": v}
                    for a, v in zip(radii, values)
                )
    write_csv(ctx.out_dir / "fig11_cells.csv", rows)
    perf = {(r["policy"], r["n_robots"], r["arena_radius"], r["run"]): r["performance"] for r in rows}
    cells = [(n, a) for n in robots for a in radii]
    per_run = [
        sum(perf[("cooperative", n, a, run)] - perf[("collective", n, a, run)] for n, a in cells) / len(cells)
        for run in range(n_runs)
    ]
    cell_gain = [
        sum(perf[("cooperative", n, a, run)] - perf[("collective", n, a, run)] for run in range(n_runs)) / n_runs
        for n, a in cells
    ]
    return [
        measurement(
            "cooperative_vs_collective",
            reading,
            *t_interval(per_run),
            cells=len(cells),
            share_ahead=sum(g > 0 for g in cell_gain) / len(cells),
            max_cell=max(cell_gain),
            cooperative=sum(r["performance"] for r in rows if r["policy"] == "cooperative") / (len(rows) / 2),
        )
    ]


PART_RUNNERS = {"fig9": part_fig9, "fig3": part_fig3, "fig4": part_fig4, "fig11": part_fig11}
