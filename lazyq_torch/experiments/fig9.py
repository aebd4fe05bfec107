"""Paper Fig. 9: lazy Q-learning vs random, center-of-gravity and A-CMOMMT against memory size.

Test setting: 10 robots, 10 moving targets, arena radius 5, 1000 steps. Each lazy run explores
its own memory (one robot among 15..25 static targets, random policy with 5% change
probability) and is tested with the memory's first 100, 200, ..., 900 entries. Lazy run r is
tested on the same world (initial placement and target paths) as baseline run r: paired.
"""

from __future__ import annotations

from lazyq_torch.experiments.common import (
    Context,
    build_sim,
    format_table,
    save_figure,
    summarize,
    write_csv,
    _pyplot,
)
from lazyq_torch.experiments.lazy import get_memory, lazy_policy
from lazyq_torch.experiments.policies import make_policy, selected_name
from lazyq_torch.experiments.runner import rollout


def run(ctx: Context) -> dict:
    from tqdm.auto import tqdm

    exp, seed = ctx.exp, int(ctx.cfg.seed)
    sizes = [int(s) for s in exp.memory_sizes]
    rows = []
    baselines = build_sim(ctx, n_envs=int(exp.n_runs))
    for name, node in exp.policies.items():
        result = rollout(
            baselines, make_policy(ctx, node), int(exp.n_steps), seed=seed, progress=ctx.progress, desc=name
        )
        rows.extend(
            {"policy": name, "memory_size": 0, "run": r, "performance": v}
            for r, v in enumerate(result.performance.tolist())
        )

    lazy_name = selected_name(ctx)
    bar = tqdm(total=int(exp.n_runs_lazy) * len(sizes), desc=lazy_name, disable=not ctx.progress)
    for run_index in range(int(exp.n_runs_lazy)):
        memory = get_memory(ctx, seed=seed + 1000 + run_index, tag=f"memory_run{run_index}", n_entries=max(sizes))
        sim = build_sim(ctx, n_envs=1, env_offset=run_index)
        for size in sizes:
            policy = lazy_policy(ctx, ctx.cfg.policy, memory=memory.truncate(size))
            result = rollout(sim, policy, int(exp.n_steps), seed=seed)
            rows.append(
                {
                    "policy": lazy_name,
                    "memory_size": size,
                    "run": run_index,
                    "performance": float(result.performance[0]),
                }
            )
            bar.update(1)
    bar.close()

    summary = summarize(rows, by=["policy", "memory_size"], value="performance")
    write_csv(ctx.out_dir / "results.csv", rows)
    write_csv(ctx.out_dir / "summary.csv", summary)
    # Metrics and tags by role (the swept lazy policy is "policy"), the same in every job of a sweep.
    for row in summary:
        if row["memory_size"] == 0:
            ctx.metrics[f"performance/baseline/{row['policy']}"] = row["mean"]
            continue
        ctx.metrics[f"performance/policy/memory_{row['memory_size']}"] = row["mean"]
        if ctx.writer is not None:
            ctx.writer.add_scalar("fig9/policy", row["mean"], row["memory_size"])

    fig = figure(summary, lazy_name, int(exp.n_runs_lazy))
    save_figure(fig, ctx.out_dir / "fig9.png", ctx, "summary/fig9")
    ctx.log(format_table(summary, ["policy", "memory_size", "n", "mean", "std", "ci95"]))
    return {"summary": summary}


BASELINE_STYLES = {
    "random": {"color": "tab:gray", "ls": ":"},
    "center_of_gravity": {"color": "tab:orange", "ls": "--"},
    "acmommt": {"color": "tab:green", "ls": "-."},
}
"""Each baseline its own colour and line style (a reader tells them apart in grey print too)."""


def figure(summary: list[dict], lazy_name: str, n_runs_lazy: int):
    """Fig. 9 from the summary rows (``summary.csv``): the lazy learner against memory size (mean
    +- std), each baseline a horizontal line with its +-std band."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    lazy_rows = sorted((r for r in summary if r["policy"] == lazy_name), key=lambda r: int(r["memory_size"]))
    ax.errorbar(
        [int(r["memory_size"]) for r in lazy_rows],
        [float(r["mean"]) for r in lazy_rows],
        yerr=[float(r["std"]) for r in lazy_rows],
        marker="o",
        capsize=3,
        color="tab:blue",
        label=f"{lazy_name} ({n_runs_lazy} runs, mean ± std)",
    )
    spare = iter(["tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan"])
    for row in summary:
        if int(row["memory_size"]) == 0:
            style = BASELINE_STYLES.get(row["policy"]) or {"color": next(spare, "black"), "ls": (0, (5, 2, 1, 2))}
            mean, std = float(row["mean"]), float(row["std"])
            ax.axhline(mean, lw=1.5, label=f"{row['policy']} ({row['n']} runs, ± std band)", **style)
            ax.axhspan(mean - std, mean + std, color=style["color"], alpha=0.08)
    ax.set_xlabel("memory size (situation-action pairs)")
    ax.set_ylabel("performance (mean fraction of targets observed)")
    ax.set_title("Fig. 9: lazy Q-learning vs memory size", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
