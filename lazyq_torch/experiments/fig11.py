"""Paper Fig. 11: cooperative (32-d, team memory, Pessimistic Algorithm) minus collective (16-d,
single-robot memory) lazy Q-learning over robots x arena radius, 15 targets.
"""

from __future__ import annotations

import functools

from lazyq_torch.experiments.common import Context, format_table, heatmap_figure, save_figure, summarize, write_csv
from lazyq_torch.experiments.fig6_8 import grid_of, surface_figure, sweep_grid
from lazyq_torch.experiments.lazy import get_memory, lazy_policy


def run(ctx: Context) -> dict:
    exp, seed = ctx.exp, int(ctx.cfg.seed)
    robots, radii = [int(r) for r in exp.robots], [float(a) for a in exp.radii]
    memories = {
        "cooperative": get_memory(ctx, exp.memories.cooperative, seed=seed + 1, tag="memory_cooperative"),
        "collective": get_memory(ctx, exp.memories.collective, seed=seed + 2, tag="memory_collective"),
    }
    makers = {
        name: functools.partial(lazy_policy, ctx, exp.policies[name], memory=memories[name])
        for name in ("cooperative", "collective")
    }
    rows = sweep_grid(ctx, makers, robots, radii, int(exp.n_runs), int(exp.n_steps), desc="fig11")
    summary = summarize(rows, by=["policy", "n_robots", "arena_radius"], value="performance")
    write_csv(ctx.out_dir / "results.csv", rows)
    write_csv(ctx.out_dir / "summary.csv", summary)
    coop, coll = grid_of(summary, "cooperative", robots, radii), grid_of(summary, "collective", robots, radii)
    gain = coop - coll
    grids = [
        ("cooperative (32-d, pessimistic)", coop),
        ("collective (16-d)", coll),
        ("Fig. 11: cooperative - collective", gain),
    ]
    save_figure(
        heatmap_figure(grids, radii, robots, diverging=(False, False, True)),
        ctx.out_dir / "fig11.png",
        ctx,
        "summary/fig11",
    )
    save_figure(surface_figure(grids, robots, radii), ctx.out_dir / "fig11_surfaces.png")
    share = float((gain > 0).float().mean())
    ctx.metrics.update(
        {
            "performance/cooperative": float(coop.mean()),
            "performance/collective": float(coll.mean()),
            "gain/mean": float(gain.mean()),
            "gain/max": float(gain.max()),
            "gain/share_positive": share,
        }
    )
    ctx.log(
        format_table(
            [
                {"learner": "cooperative", "mean over grid": float(coop.mean()), "max": float(coop.max())},
                {"learner": "collective", "mean over grid": float(coll.mean()), "max": float(coll.max())},
                {"learner": "gain", "mean over grid": float(gain.mean()), "max": float(gain.max())},
            ]
        )
    )
    ctx.log(f"cooperative beats collective on {share:.0%} of the grid")
    return {"summary": summary}
