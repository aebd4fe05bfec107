"""Paper Fig. 2 (random robots) and Fig. 10 (lazy-learned robots): trajectories in the arena."""

from __future__ import annotations

from lazyq_torch.experiments.common import Context, build_sim, save_figure, trajectory_figure, write_csv
from lazyq_torch.experiments.policies import make_policy, selected_name
from lazyq_torch.experiments.runner import rollout


def run(ctx: Context) -> dict:
    exp = ctx.exp
    sim = build_sim(ctx, n_envs=1)
    name = selected_name(ctx)
    policy = make_policy(ctx, ctx.cfg.policy)
    result = rollout(
        sim,
        policy,
        int(exp.n_steps),
        seed=int(ctx.cfg.seed),
        record_trajectories=True,
        progress=ctx.progress,
        desc=name,
    )
    rows = []
    for kind, positions in (("robot", result.robot_pos[:, 0]), ("target", result.target_pos[:, 0])):
        for step, frame in enumerate(positions.cpu().tolist()):
            for agent, (x, y) in enumerate(frame):
                rows.append({"step": step, "kind": kind, "id": agent, "x": x, "y": y})
    write_csv(ctx.out_dir / "trajectories.csv", rows)
    performance = float(result.performance[0])
    write_csv(ctx.out_dir / "results.csv", [{"policy": name, "run": 0, "performance": performance}])
    ctx.metrics["performance/policy"] = performance  # by role: the same metric in every job of a sweep
    title = (
        f"{exp.figure}: {sim.n_robots} {name} robots, {sim.n_targets} targets, radius "
        f"{float(sim.arena_radius[0]):g}, {exp.n_steps} steps (performance {performance:.3f})"
    )
    fig = trajectory_figure(
        result.robot_pos[:, 0], result.target_pos[:, 0], float(sim.arena_radius[0]), sim.sensor_range.tolist(), title
    )
    save_figure(fig, ctx.out_dir / f"{exp.figure}.png", ctx, "trajectories/policy")
    ctx.log(f"{exp.figure}: performance of {name} = {performance:.4f}; wrote {exp.figure}.png, trajectories.csv")
    return {"performance": performance}
