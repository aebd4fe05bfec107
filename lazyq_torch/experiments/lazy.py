"""Lazy memories and lazy policies for the experiments: built by exploration or loaded from a file."""

from __future__ import annotations

import functools

from pathlib import Path
from typing import Optional

import torch
from hydra.utils import instantiate, to_absolute_path
from omegaconf import DictConfig, OmegaConf

from lazyq_torch.experiments.common import Context, build_sim, write_csv
from lazyq_torch.memory import LazyMemory, explore
from lazyq_torch.policies.base import Policy


def explore_memory(ctx: Context, node: DictConfig, seed: int, n_entries: Optional[int] = None) -> LazyMemory:
    """Explore once with the memory node's policy and world.

    The number of targets is drawn uniformly in ``[n_targets_min, n_targets_max]`` from ``seed``
    (the paper's Fig. 9 memories come from 15..25 targets). ``n_entries`` overrides the length:
    enough steps are run for that many entries, then the memory is cut to exactly that size.
    """
    generator = torch.Generator().manual_seed(int(seed))
    low, high = int(node.n_targets_min), int(node.n_targets_max)
    if high < low:
        raise ValueError(f"memory.n_targets_max={high} must be >= memory.n_targets_min={low}")
    n_targets = int(torch.randint(low, high + 1, (1,), generator=generator))
    sim_overrides = OmegaConf.to_container(node.sim, resolve=True)
    sim = build_sim(ctx, **sim_overrides, n_targets=n_targets, seed=int(seed))
    per_step = sim.n_envs * sim.n_robots
    n_steps = int(node.n_steps) if n_entries is None else -(-int(n_entries) // per_step)
    memory = explore(sim, instantiate(node.policy), n_steps, progress=ctx.progress)
    return memory if n_entries is None else memory.truncate(int(n_entries))


def get_memory(
    ctx: Context,
    node: Optional[DictConfig] = None,
    *,
    seed: Optional[int] = None,
    tag: str = "memory",
    n_entries: Optional[int] = None,
) -> LazyMemory:
    """The memory of a job: loaded from ``node.path`` when set, else explored (and saved)."""
    node = ctx.cfg.memory if node is None else node
    seed = int(ctx.cfg.seed) if seed is None else int(seed)
    if node.get("path"):
        memory = LazyMemory.load(Path(to_absolute_path(str(node.path))), device=ctx.device)
        if n_entries is not None:
            memory = memory.truncate(min(int(n_entries), len(memory)))
    else:
        memory = explore_memory(ctx, node, seed, n_entries)
        if node.get("save", False):
            memory.save(ctx.out_dir / f"{tag}.safetensors")
    record_memory(ctx, tag, memory)
    return memory


def record_memory(ctx: Context, tag: str, memory: LazyMemory) -> None:
    """Append the memory's p+/p0/p- (docs/design.md §3.3) to <job dir>/memories.csv."""
    fractions = memory.utility_fractions()
    rows = getattr(ctx, "_memory_rows", [])
    rows.append(
        {
            "memory": tag,
            "entries": len(memory),
            "dim": memory.dim,
            "p_positive": fractions["positive"],
            "p_null": fractions["null"],
            "p_negative": fractions["negative"],
        }
    )
    ctx._memory_rows = rows  # type: ignore[attr-defined]
    write_csv(ctx.out_dir / "memories.csv", rows)


def lazy_policy(ctx: Context, node: DictConfig, memory: Optional[LazyMemory] = None) -> Policy:
    """A lazy-Q policy from its node (whose ``aggregator`` is the job's group unless the node sets
    its own), with the job's matcher group and a memory."""
    memory = get_memory(ctx) if memory is None else memory
    # Objects go in at call time: Hydra would turn a dataclass kwarg (the memory) into a config.
    build = instantiate(node, _partial_=True)
    if "aggregator" not in node:  # the job's aggregator group, unless the node has its own
        build = functools.partial(build, aggregator=instantiate(ctx.cfg.aggregator))
    return build(memory=memory, matcher=instantiate(ctx.cfg.matcher), seed=int(ctx.cfg.seed))
