"""Paper Figs. 6, 7, 8: center-of-gravity and A-CMOMMT over robots x arena radius, and the gain.

For each team size the runs and the arena radii of the sweep are batched into the E dimension
(the simulator takes a per-environment radius), so the loop is over team sizes only.
"""

from __future__ import annotations

import functools

import torch

from lazyq_torch.experiments.common import (
    Context,
    build_sim,
    format_table,
    heatmap_figure,
    save_figure,
    summarize,
    write_csv,
    _pyplot,
)
from lazyq_torch.experiments.parallel import map_unordered
from lazyq_torch.experiments.policies import make_policy
from lazyq_torch.experiments.runner import rollout


def _sweep_cell(shared: tuple, task: tuple[int, int, str]) -> list[float]:
    """Performance (E,) of one (team size index, team size, policy) cell; also run in workers."""
    ctx, policies, radius, n_envs, n_steps = shared
    i, n_robots, name = task
    sim = build_sim(ctx, n_envs=n_envs, n_robots=int(n_robots), arena_radius=radius, env_offset=i * n_envs)
    result = rollout(sim, policies[name](), n_steps, seed=int(ctx.cfg.seed))
    return result.performance.tolist()


SERIAL_WORK = 200_000
"""Robot-steps (robots x environments x steps, summed over a sweep's tasks) below which a sweep
runs in this process: starting the workers (a forkserver, torch imported in each) costs seconds,
more than such a sweep takes serially (the rows are the same either way)."""


def sweep_workers(n_tasks: int, work: int | None = None) -> int:
    """Processes for a sweep: the CPUs of this job, when each runs one torch thread.

    One process when torch uses several threads (they would compete), inside a Hydra multirun
    (its launcher already runs jobs in parallel), off Linux and macOS (the workers come from a
    forkserver: :mod:`lazyq_torch.experiments.parallel`), when the sweep's ``work`` (robot-steps)
    is below :data:`SERIAL_WORK`, or with ``LAZYQ_SWEEP_WORKERS=1``; ``LAZYQ_SWEEP_WORKERS=n``
    sets the number whatever the work.
    """
    import os
    import sys

    setting = os.environ.get("LAZYQ_SWEEP_WORKERS")
    if setting:
        return max(1, min(int(setting), n_tasks))
    if not sys.platform.startswith(("linux", "darwin")) or torch.get_num_threads() != 1:
        return 1
    if work is not None and work < SERIAL_WORK:
        return 1
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        if HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN:
            return 1
    except (ImportError, ValueError):
        pass
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cpus, n_tasks))


def sweep_grid(
    ctx: Context, policies: dict, robots: list[int], radii: list[float], n_runs: int, n_steps: int, desc: str = "sweep"
) -> list[dict]:
    """Performance of each policy on every (team size, radius, run) cell: tidy rows.

    Environment ``e = radius_index * n_runs + run`` of team size index ``i`` draws the random
    numbers of global environment ``i * len(radii) * n_runs + e``, so each cell is its own stream
    and the same cell gets the same world for every policy.

    The (team size, policy) cells are independent (each builds its world and a fresh policy), so
    they run on :func:`sweep_workers` processes (:func:`~lazyq_torch.experiments.parallel.map_unordered`:
    ``policies`` then maps names to picklable makers, e.g. :func:`functools.partial` of
    :func:`make_policy`), largest teams first; the rows, in the order of a serial sweep, are the
    same whatever the number of processes.
    """
    from tqdm.auto import tqdm

    n_envs = len(radii) * n_runs
    radius = torch.tensor(radii, dtype=torch.float32).repeat_interleave(n_runs)
    tasks = [(i, int(n_robots), name) for i, n_robots in enumerate(robots) for name in policies]
    workers = sweep_workers(len(tasks), work=sum(n_robots for _, n_robots, _ in tasks) * n_envs * n_steps)
    order = sorted(tasks, key=lambda task: -task[1]) if workers > 1 else tasks
    results: dict[tuple[int, int, str], list[float]] = {}
    with tqdm(total=len(tasks), desc=desc, disable=not ctx.progress) as bar:
        for task, performance in map_unordered(_sweep_cell, (ctx, policies, radius, n_envs, n_steps), order, workers):
            results[task] = performance
            bar.update(1)
    rows = []
    for task in tasks:
        _, n_robots, name = task
        for e, value in enumerate(results[task]):
            rows.append(
                {
                    "policy": name,
                    "n_robots": n_robots,
                    "arena_radius": float(radii[e // n_runs]),
                    "run": e % n_runs,
                    "performance": value,
                }
            )
    return rows


def grid_of(summary: list[dict], policy: str, robots: list[int], radii: list[float]) -> torch.Tensor:
    """(len(robots), len(radii)) mean performance of one policy."""
    index = {(row["n_robots"], row["arena_radius"]): row["mean"] for row in summary if row["policy"] == policy}
    return torch.tensor([[index[(r, float(a))] for a in radii] for r in robots])


def surface_figure(grids, robots, radii):
    plt = _pyplot()
    fig = plt.figure(figsize=(5.2 * len(grids), 4.6))
    x, y = torch.meshgrid(
        torch.tensor(radii, dtype=torch.float32), torch.tensor(robots, dtype=torch.float32), indexing="xy"
    )
    for i, (title, grid) in enumerate(grids):
        ax = fig.add_subplot(1, len(grids), i + 1, projection="3d")
        ax.plot_surface(x.numpy(), y.numpy(), grid.numpy(), cmap="viridis", edgecolor="none")
        ax.set_xlabel("arena radius")
        ax.set_ylabel("robots")
        ax.set_title(title)
    fig.tight_layout()
    return fig


def run(ctx: Context) -> dict:
    exp = ctx.exp
    robots, radii = [int(r) for r in exp.robots], [float(a) for a in exp.radii]
    nodes = {"center_of_gravity": exp.policies.center_of_gravity, "acmommt": exp.policies.acmommt}
    makers = {name: functools.partial(make_policy, ctx, node) for name, node in nodes.items()}
    rows = sweep_grid(ctx, makers, robots, radii, int(exp.n_runs), int(exp.n_steps), desc="fig6_8")
    summary = summarize(rows, by=["policy", "n_robots", "arena_radius"], value="performance")
    write_csv(ctx.out_dir / "results.csv", rows)
    write_csv(ctx.out_dir / "summary.csv", summary)

    cog, acm = grid_of(summary, "center_of_gravity", robots, radii), grid_of(summary, "acmommt", robots, radii)
    gain = acm - cog
    grids = [
        ("Fig. 6: center of gravity", cog),
        ("Fig. 7: A-CMOMMT", acm),
        ("Fig. 8: A-CMOMMT - center of gravity", gain),
    ]
    save_figure(
        heatmap_figure(grids, radii, robots, diverging=(False, False, True)),
        ctx.out_dir / "fig6_8.png",
        ctx,
        "summary/fig6_8",
    )
    save_figure(surface_figure(grids, robots, radii), ctx.out_dir / "fig6_8_surfaces.png")

    ctx.metrics.update(
        {
            "performance/center_of_gravity": float(cog.mean()),
            "performance/acmommt": float(acm.mean()),
            "gain/mean": float(gain.mean()),
            "gain/max": float(gain.max()),
        }
    )
    if ctx.writer is not None:
        for i, n_robots in enumerate(robots):
            ctx.writer.add_scalar("fig6_8/center_of_gravity", float(cog[i].mean()), n_robots)
            ctx.writer.add_scalar("fig6_8/acmommt", float(acm[i].mean()), n_robots)
            ctx.writer.add_scalar("fig6_8/gain", float(gain[i].mean()), n_robots)
    best = torch.argmax(gain).item()
    r_best, a_best = robots[best // len(radii)], radii[best % len(radii)]
    ctx.log(
        format_table(
            [
                {"policy": "center_of_gravity", "mean over grid": float(cog.mean()), "max": float(cog.max())},
                {"policy": "acmommt", "mean over grid": float(acm.mean()), "max": float(acm.max())},
                {"policy": "gain (acmommt - cog)", "mean over grid": float(gain.mean()), "max": float(gain.max())},
            ]
        )
    )
    ctx.log(f"largest gain {float(gain.max()):.3f} at {r_best} robots, radius {a_best:g}")
    return {"summary": summary}
