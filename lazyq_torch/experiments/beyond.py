"""Beyond the paper (docs/beyond.md): every lazy variant against the hand-written baselines.

Two parts, each optional (``experiment.parts``):

* ``fig9``: the paper's Fig. 9 setting (10 robots, 10 moving targets, arena radius 5, 1000
  steps). Lazy run r explores its own memory (``memory`` node: one robot among 15..25 static
  targets, radius-1.5 arena, 900 entries; the seeds of ``experiment=fig9``, so ``lazy_q`` here
  is fig9's lazy learner) and is tested on world r, which is also baseline run r: every variant
  faces the same worlds with the same memories, and the paired difference to center-of-gravity
  is reported beside the intervals.
* ``fig11``: the paper's Fig. 11 grid (robots x arena radius, 15 targets). Each variant runs as a
  cooperative learner (32-d situations, team memory) and as its collective counterpart (the
  same config with 16-d situations and the single-robot memory, plus
  ``experiment.fig11.collective`` overrides), next to random, center-of-gravity and A-CMOMMT,
  all on the same worlds per cell.

Outputs in the job directory: ``results.csv`` (one row per run), ``summary.csv`` (mean, std and
95% t-interval per part and policy; for fig11 over the per-run grid averages), ``fig11_cells.csv``
(per cell), ``comparisons.csv`` (the two targets of docs/beyond.md), ``memories.csv``,
``beyond_fig9.png``, ``beyond_fig11.png``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from lazyq_torch.experiments.common import (
    Context,
    build_sim,
    format_table,
    mean_std_ci,
    save_figure,
    summarize,
    write_csv,
    _pyplot,
)
from lazyq_torch.experiments.fig6_8 import sweep_grid, sweep_workers
from lazyq_torch.experiments.lazy import get_memory, lazy_policy
from lazyq_torch.experiments.parallel import map_unordered
from lazyq_torch.experiments.policies import make_policy
from lazyq_torch.experiments.runner import rollout

PARTS = ("fig9", "fig11")
COG = "center_of_gravity"


def run(ctx: Context) -> dict:
    exp = ctx.exp
    parts = [str(p) for p in exp.parts]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        raise ValueError(f"experiment.parts: unknown parts {unknown}; expected a subset of {list(PARTS)}")
    rows: list[dict] = []
    summary: list[dict] = []
    comparisons: list[dict] = []
    if "fig9" in parts:
        part_rows, part_summary, part_comparisons = run_fig9(ctx)
        rows += part_rows
        summary += part_summary
        comparisons += part_comparisons
    if "fig11" in parts:
        part_rows, part_summary, part_comparisons = run_fig11(ctx)
        rows += part_rows
        summary += part_summary
        comparisons += part_comparisons
    write_csv(ctx.out_dir / "results.csv", rows)
    write_csv(ctx.out_dir / "summary.csv", summary)
    write_csv(ctx.out_dir / "comparisons.csv", comparisons)
    ctx.log(format_table(summary, ["part", "policy", "n", "mean", "ci95", "low", "high"]))
    if comparisons:
        ctx.log(format_table(comparisons))
    return {"summary": summary, "comparisons": comparisons}


# ---------------------------------------------------------------------------------- helpers
def _variant(ctx: Context, node: DictConfig, memory, **overrides: Any):
    """A lazy policy from a variant node (plus overrides), with the job's matcher and seed."""
    if overrides:
        node = OmegaConf.merge(node, overrides)
    return lazy_policy(ctx, node, memory=memory)


def _with_interval(row: dict) -> dict:
    row = dict(row)
    row["low"], row["high"] = row["mean"] - row["ci95"], row["mean"] + row["ci95"]
    return row


def _paired(values: list[float], reference: list[float]) -> dict:
    stats = mean_std_ci([v - r for v, r in zip(values, reference)])
    return {"paired_diff": stats["mean"], "paired_ci95": stats["ci95"]}


# ---------------------------------------------------------------------------------- fig9
def run_fig9(ctx: Context) -> tuple[list[dict], list[dict], list[dict]]:
    from tqdm.auto import tqdm

    exp, seed = ctx.exp, int(ctx.cfg.seed)
    part = exp.fig9
    world = {"n_robots": int(part.n_robots), "n_targets": int(part.n_targets), "arena_radius": float(part.arena_radius)}
    n_runs, n_steps = int(part.n_runs), int(part.n_steps)
    n_baseline_runs = max(int(part.n_runs_baselines), n_runs)
    rows: list[dict] = []

    baselines = build_sim(ctx, n_envs=n_baseline_runs, **world)
    for name, node in exp.baselines.items():
        result = rollout(baselines, make_policy(ctx, node), n_steps, seed=seed, progress=ctx.progress, desc=name)
        rows.extend(
            {"part": "fig9", "policy": name, "learner": "baseline", "run": r, "performance": v}
            for r, v in enumerate(result.performance.tolist())
        )

    variants = exp.variants
    # Memories first (they are recorded in memories.csv and saved by this process), then the
    # runs, independent of each other, on worker processes like sweep_grid's cells.
    memories = [
        get_memory(
            ctx, ctx.cfg.memory, seed=seed + 1000 + r, tag=f"memory_fig9_run{r}", n_entries=int(part.memory_size)
        )
        for r in range(n_runs)
    ]
    lazy: dict[int, dict[str, float]] = {}
    with tqdm(total=n_runs, desc="beyond fig9", disable=not ctx.progress) as bar:
        for r, performance in map_unordered(
            _fig9_run,
            (ctx, memories, variants, world, n_steps),
            range(n_runs),
            sweep_workers(n_runs, work=n_runs * len(variants) * n_steps * int(world["n_robots"])),
        ):
            lazy[r] = performance
            bar.update(1)
    for name in variants:
        rows.extend(
            {"part": "fig9", "policy": name, "learner": "lazy", "run": r, "performance": lazy[r][name]}
            for r in range(n_runs)
        )

    summary = [_with_interval({"part": "fig9", **row}) for row in summarize(rows, by=["policy"], value="performance")]
    by_policy = {row["policy"]: row for row in summary}
    runs = {}
    for row in rows:
        runs.setdefault(row["policy"], {})[row["run"]] = row["performance"]
    comparisons = []
    if COG in by_policy:
        cog = by_policy[COG]
        for name in variants:
            mine = by_policy[name]
            paired = _paired([runs[name][r] for r in range(n_runs)], [runs[COG][r] for r in range(n_runs)])
            comparisons.append(
                {
                    "part": "fig9",
                    "variant": name,
                    "comparison": f"{name} vs {COG}",
                    "mean": mine["mean"],
                    "reference_mean": cog["mean"],
                    "difference": mine["mean"] - cog["mean"],
                    **paired,
                    "target_reached": bool(mine["low"] > cog["high"]),  # non-overlapping 95% intervals
                }
            )
    for row in summary:
        ctx.metrics[f"fig9/{row['policy']}"] = row["mean"]
    save_figure(_fig9_figure(summary, part), ctx.out_dir / "beyond_fig9.png", ctx, "beyond/fig9")
    return rows, summary, comparisons


def _fig9_run(shared: tuple, run_index: int) -> dict[str, float]:
    """Every variant on world ``run_index`` with memory ``run_index`` (also run in workers)."""
    ctx, memories, variants, world, n_steps = shared
    sim = build_sim(ctx, n_envs=1, env_offset=run_index, **world)
    performance = {}
    for name, node in variants.items():
        result = rollout(sim, _variant(ctx, node, memories[run_index]), n_steps, seed=int(ctx.cfg.seed))
        performance[name] = float(result.performance[0])
    return performance


def _fig9_figure(summary: list[dict], part: DictConfig):
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 0.42 * len(summary) + 1.6))
    ordered = sorted(summary, key=lambda r: r["mean"])
    names = [r["policy"] for r in ordered]
    colours = ["tab:gray" if r["policy"] in ("random", COG, "acmommt") else "tab:blue" for r in ordered]
    ax.barh(names, [r["mean"] for r in ordered], xerr=[r["ci95"] for r in ordered], color=colours, capsize=3)
    cog = next((r for r in summary if r["policy"] == COG), None)
    if cog is not None:
        ax.axvspan(cog["low"], cog["high"], color="tab:orange", alpha=0.2, label="center-of-gravity 95% CI")
        ax.legend(fontsize=8, loc="lower right")
    ax.set_xlabel("performance (mean fraction of targets observed, 95% t-interval)")
    ax.set_title(
        f"Fig. 9 setting: R={part.n_robots}, M={part.n_targets}, radius {part.arena_radius}, "
        f"memory {part.memory_size}, {part.n_steps} steps",
        fontsize=9,
    )
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------------------------- fig11
def run_fig11(ctx: Context) -> tuple[list[dict], list[dict], list[dict]]:
    exp, seed = ctx.exp, int(ctx.cfg.seed)
    part = exp.fig11
    robots, radii = [int(r) for r in part.robots], [float(a) for a in part.radii]
    n_runs = int(part.n_runs)
    # sweep_grid builds its worlds from the job's sim node: this part's number of targets.
    cfg = OmegaConf.merge(ctx.cfg, {"sim": {"n_targets": int(part.n_targets)}})
    part_ctx = dataclasses.replace(ctx, cfg=cfg)
    part_ctx._memory_rows = getattr(ctx, "_memory_rows", [])  # type: ignore[attr-defined]
    memories = {
        "cooperative": get_memory(part_ctx, part.memories.cooperative, seed=seed + 1, tag="memory_fig11_cooperative"),
        "collective": get_memory(part_ctx, part.memories.collective, seed=seed + 2, tag="memory_fig11_collective"),
    }
    ctx._memory_rows = part_ctx._memory_rows  # type: ignore[attr-defined]
    collective_overrides = part.collective
    makers: dict = {}
    for name, node in exp.baselines.items():
        makers[name] = functools.partial(make_policy, part_ctx, node)
    for name, node in exp.variants.items():
        overrides = OmegaConf.to_container(collective_overrides.get(name, collective_overrides.default), resolve=True)
        makers[f"{name}:cooperative"] = functools.partial(_variant, part_ctx, node, memories["cooperative"])
        makers[f"{name}:collective"] = functools.partial(_variant, part_ctx, node, memories["collective"], **overrides)
    grid_rows = sweep_grid(part_ctx, makers, robots, radii, n_runs, int(part.n_steps), desc="beyond fig11")
    rows = []
    for row in grid_rows:
        name, _, learner = row["policy"].partition(":")
        rows.append(
            {
                "part": "fig11",
                "policy": row["policy"],
                "variant": name,
                "learner": learner or "baseline",
                "n_robots": row["n_robots"],
                "arena_radius": row["arena_radius"],
                "run": row["run"],
                "performance": row["performance"],
            }
        )

    cells = [
        _with_interval(row) for row in summarize(rows, by=["policy", "n_robots", "arena_radius"], value="performance")
    ]
    write_csv(ctx.out_dir / "fig11_cells.csv", cells)
    # Grid level: each run's average over the cells is one sample (n = n_runs).
    per_run: dict = {}
    for row in rows:
        per_run.setdefault((row["policy"], row["run"]), []).append(row["performance"])
    grid_rows_avg = [{"policy": p, "run": r, "performance": sum(v) / len(v)} for (p, r), v in per_run.items()]
    summary = [
        _with_interval({"part": "fig11", **row}) for row in summarize(grid_rows_avg, by=["policy"], value="performance")
    ]

    cell_mean = {(r["policy"], r["n_robots"], r["arena_radius"]): r for r in cells}
    by_cell_run = {(r["policy"], r["n_robots"], r["arena_radius"], r["run"]): r["performance"] for r in rows}
    comparisons = []
    gains = {}
    for name in exp.variants:
        coop, coll = f"{name}:cooperative", f"{name}:collective"
        gain = torch.tensor(
            [[cell_mean[(coop, n, a)]["mean"] - cell_mean[(coll, n, a)]["mean"] for a in radii] for n in robots]
        )
        significant = 0
        for n in robots:
            for a in radii:
                diff = _paired(
                    [by_cell_run[(coop, n, a, r)] for r in range(n_runs)],
                    [by_cell_run[(coll, n, a, r)] for r in range(n_runs)],
                )
                significant += int(diff["paired_diff"] - diff["paired_ci95"] > 0)
        gains[name] = gain
        share = float((gain > 0).float().mean())
        comparisons.append(
            {
                "part": "fig11",
                "variant": name,
                "comparison": f"{coop} vs {coll}",
                "mean": float(next(r["mean"] for r in summary if r["policy"] == coop)),
                "reference_mean": float(next(r["mean"] for r in summary if r["policy"] == coll)),
                "difference": float(gain.mean()),
                "cells": gain.numel(),
                "share_cells_better": share,
                "share_cells_significant": significant / gain.numel(),
                "target_reached": bool(share > 0.5),  # better on most of the grid
            }
        )
        ctx.metrics[f"fig11/{name}/share_cells_better"] = share
    for row in summary:
        ctx.metrics[f"fig11/{row['policy']}"] = row["mean"]
    if gains:
        save_figure(_fig11_figure(gains, robots, radii), ctx.out_dir / "beyond_fig11.png", ctx, "beyond/fig11")
    return rows, summary, comparisons


def _fig11_figure(gains: dict, robots: list[int], radii: list[float]):
    """One heat map of cooperative - collective per variant, 4 per row, one shared colour scale."""
    plt = _pyplot()
    n = len(gains)
    n_cols = min(4, n)
    n_rows = -(-n // n_cols)
    fig, axes = plt.subplots(
        n_rows, n_cols, figsize=(3.3 * n_cols + 1.2, 3.3 * n_rows), squeeze=False, layout="constrained"
    )  # titles and axis labels never overlap
    vmax = max(float(g.abs().max()) for g in gains.values()) or 1.0
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    for ax, (name, gain) in zip(axes.flat, gains.items()):
        image = ax.imshow(gain, origin="lower", aspect="auto", cmap="RdBu_r", vmin=-vmax, vmax=vmax)
        ax.set_xticks(range(len(radii)), [f"{a:g}" for a in radii])
        ax.set_yticks(range(len(robots)), [str(r) for r in robots])
        ax.set_xlabel("arena radius", fontsize=8)
        ax.set_ylabel("robots", fontsize=8)
        ax.set_title(f"{name}: {float((gain > 0).float().mean()):.0%} of cells > 0", fontsize=9)
    fig.colorbar(image, ax=list(axes.flat[:n]), shrink=0.9, label="cooperative - collective")
    fig.suptitle(
        "Fig. 11 grid: each variant's cooperative (32-d, team memory) minus collective (16-d) learner", fontsize=10
    )
    return fig
