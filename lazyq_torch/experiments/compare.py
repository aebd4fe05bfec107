"""The default experiment: several policies on one setting, side by side (paper Fig. 9's baselines).

All policies run on the same seeds: target motion never depends on the robots, so every policy
faces the same initial placements and the same target paths (common random numbers), which
makes the comparison paired.
"""

from __future__ import annotations

from lazyq_torch.experiments.common import (
    Context,
    build_sim,
    format_table,
    save_figure,
    summarize,
    trajectory_figure,
    write_csv,
    _pyplot,
)
from lazyq_torch.experiments.policies import make_policy, selected_policies
from lazyq_torch.experiments.runner import rollout


def run(ctx: Context) -> dict:
    """Each policy of :func:`~lazyq_torch.experiments.policies.selected_policies` on the same
    worlds: ``results.csv`` (policy, run, performance), ``summary.csv``, ``compare.png``, one
    ``trajectories_<policy>.png`` each. The job's metrics and TensorBoard tags name a policy by its
    role (``performance/policy``, ``performance/baseline/acmommt``), so the jobs of a sweep over
    ``policy`` share them."""
    exp = ctx.exp
    sim = build_sim(ctx, n_envs=int(exp.n_runs))
    rows, curves = [], {}
    chosen = selected_policies(ctx)
    for selected in chosen:
        name, tag = selected.label, selected.tag
        policy = make_policy(ctx, selected.node)
        result = rollout(
            sim,
            policy,
            int(exp.n_steps),
            seed=int(ctx.cfg.seed),
            record_trajectories=True,
            progress=ctx.progress,
            desc=name,
        )
        curves[name] = result.observed_fraction.mean(1).cpu()
        for run_index, value in enumerate(result.performance.tolist()):
            rows.append({"policy": name, "run": run_index, "performance": value})
        if ctx.writer is not None:
            mean_count = result.count.float().mean(1).tolist()
            mean_reward = result.reward.float().mean(1).tolist()
            for t, value in enumerate(curves[name].tolist()):
                ctx.writer.add_scalar(f"{tag}/observed_fraction", value, t + 1)
                ctx.writer.add_scalar(f"{tag}/count", mean_count[t], t + 1)
                ctx.writer.add_scalar(f"{tag}/reward", mean_reward[t], t + 1)
            ctx.writer.add_scalar(f"charts/{tag}/steps_per_second", result.n_steps / result.seconds, 0)
        fig = trajectory_figure(
            result.robot_pos[:, 0],
            result.target_pos[:, 0],
            float(sim.arena_radius[0]),
            sim.sensor_range.tolist(),
            f"{name}: environment 0",
        )
        save_figure(fig, ctx.out_dir / f"trajectories_{selected.file_name}.png", ctx, f"trajectories/{tag}")

    summary = summarize(rows, by=["policy"], value="performance")
    write_csv(ctx.out_dir / "results.csv", rows)
    write_csv(ctx.out_dir / "summary.csv", summary)
    tags = {selected.label: selected.tag for selected in chosen}
    for row in summary:
        ctx.metrics[f"performance/{tags[row['policy']]}"] = row["mean"]

    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    for name, curve in curves.items():
        left.plot(range(1, len(curve) + 1), curve, label=name, lw=1)
    left.set_xlabel("step")
    left.set_ylabel("fraction of targets observed (mean over runs)")
    left.legend()
    names = [row["policy"] for row in summary]
    right.bar(
        names, [row["mean"] for row in summary], yerr=[row["ci95"] for row in summary], capsize=4, color="tab:gray"
    )
    right.set_ylabel("performance (mean, 95% CI)")
    right.set_title(
        f"R={sim.n_robots}, M={sim.n_targets}, radius={float(sim.arena_radius[0]):g}, "
        f"{exp.n_runs} runs x {exp.n_steps} steps",
        fontsize=9,
    )
    fig.tight_layout()
    save_figure(fig, ctx.out_dir / "compare.png", ctx, "summary/compare")
    ctx.log(format_table(summary, ["policy", "n", "mean", "std", "ci95"]))
    return {"summary": summary}
