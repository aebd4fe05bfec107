"""Why lazy Q stays below center-of-gravity on the Fig. 9 setting: how often each policy loses a target.

Replays the Fig. 9 part of ``experiment=fidelity`` (the same 20 worlds, the same memory per run, the
same seeds: the performances equal the job's ``fig9_runs.csv`` exactly, which this script checks
when given the job directory) and counts, per policy, over every target and step:

- ``observed``: the fraction of (target, step) observed (the paper's performance);
- ``losses_per_100``: targets that go from observed to unobserved, per target per 100 steps;
- ``acquisitions_per_100``: targets that go from unobserved to observed, per target per 100 steps;
- ``mean_watch``: the mean length (steps) of a spell during which a target stays observed;
- ``idle_robots``: the fraction of (robot, step) in which a robot senses no target.

Run from the repository root: the baselines under each of ``--readings``, lazy Q (its largest
memory) under each of ``--lazy-readings`` (a reading of a baseline leaves lazy Q's runs as in
``base``)::

    python results/fidelity/target_losses.py results/fidelity/target_losses.csv \\
        --check results/fidelity/jobs/base \\
        --readings base speed_25 speed_50 speed_100 cog_full_speed cog_wander_redraw \\
        --lazy-readings base k_1 speed_25 speed_100
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from lazyq_torch.app import CONFIG_DIR
from lazyq_torch.experiments import fidelity
from lazyq_torch.experiments.common import Context, build_sim
from lazyq_torch.experiments.policies import make_policy
from lazyq_torch.stats import t_interval


def replay(sim, policy, n_steps: int, seed: int) -> dict[str, torch.Tensor]:
    """Per-environment counts of one rollout (as :func:`lazyq_torch.experiments.runner.rollout` runs it)."""
    policy.reset()
    situations = sim.reset(seed)
    previous = sim.observed.clone()
    observed = losses = acquisitions = idle = torch.zeros(sim.n_envs, dtype=torch.float64)
    for _ in range(n_steps):
        result = sim.step(policy.act(situations, sim))
        situations, now = result.situations, result.observed
        observed = observed + now.double().mean(-1)
        losses = losses + (previous & ~now).double().sum(-1)
        acquisitions = acquisitions + (~previous & now).double().sum(-1)
        idle = idle + (~sim.target_offsets()[2].any(-1)).double().mean(-1)
        previous = now
    m, t = sim.n_targets, float(n_steps)
    return {"observed": observed / t, "losses_per_100": losses / (m * t) * 100,
            "acquisitions_per_100": acquisitions / (m * t) * 100,
            "mean_watch": observed * m / losses.clamp_min(1), "idle_robots": idle / t}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--readings", nargs="+", default=["base", "cog_full_speed", "cog_wander_redraw"])
    parser.add_argument("--lazy-readings", nargs="+", default=["base"])
    parser.add_argument("--check", type=Path, help="a base job directory whose fig9_runs.csv the replay must equal")
    args = parser.parse_args(argv)
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose(config_name="config", overrides=["experiment=fidelity"])
    torch.set_num_threads(int(cfg.n_threads))
    ctx = Context(cfg=cfg, out_dir=Path("/tmp"), device=torch.device(cfg.device))
    spec, seed = ctx.exp.fig9, int(cfg.seed)
    n_runs, n_steps, size = int(spec.n_runs), int(spec.n_steps), max(int(s) for s in spec.memory_sizes)
    world = {"n_robots": int(spec.n_robots), "n_targets": int(spec.n_targets), "arena_radius": float(spec.arena_radius)}
    rows, values = [], {}
    for reading in args.readings:
        exp = compose_reading(reading)
        _, choices = fidelity.reading_choices(exp)
        world["target_max_speed"] = fidelity.target_speed(ctx, choices)
        worlds = build_sim(ctx, n_envs=n_runs, **world)
        for name in ("random", "center_of_gravity", "acmommt"):
            values[(reading, name)] = replay(worlds, make_policy(ctx, fidelity.baseline_node(ctx, name, choices)),
                                             n_steps, seed)
    for reading in args.lazy_readings:
        _, choices = fidelity.reading_choices(compose_reading(reading))
        memories = fidelity.explore_batch(ctx, fidelity.single_robot_node(ctx, choices),
                                          [seed + 1000 + r for r in range(n_runs)], n_entries=size)
        node, encoding = fidelity.lazy_node(ctx, choices), str(choices["sensor_encoding"])
        world["target_max_speed"] = fidelity.target_speed(ctx, choices)
        lazy = [replay(build_sim(ctx, n_envs=1, env_offset=run, **world),
                       fidelity.encoded_lazy_policy(ctx, node, memory.truncate(size), encoding), n_steps, seed)
                for run, memory in enumerate(memories)]
        values[(reading, f"lazy_q_{size}")] = {key: torch.cat([r[key] for r in lazy]) for key in lazy[0]}
    if args.check is not None:
        expected = {(r["policy"], int(r["run"])): float(r["performance"])
                    for r in csv.DictReader(open(args.check / "fig9_runs.csv"))}
        for policy in ("random", "center_of_gravity", "acmommt", f"lazy_q_{size}"):
            got = values[("base", policy)]["observed"].float().tolist()
            want = [expected[(policy, run)] for run in range(n_runs)]
            if any(abs(a - b) > 1e-6 for a, b in zip(got, want)):
                print(f"error: the replay of {policy} differs from {args.check}/fig9_runs.csv", file=sys.stderr)
                return 1
        print(f"the replay equals {args.check}/fig9_runs.csv")
    for (reading, policy), metrics in values.items():
        row = {"reading": reading, "policy": policy}
        for key, tensor in metrics.items():
            mean, low, high, _ = t_interval(tensor.tolist())
            row.update({key: round(mean, 4), f"{key}_low": round(low, 4), f"{key}_high": round(high, 4)})
        rows.append(row)
        print(", ".join(f"{k}={v}" for k, v in row.items() if not k.endswith(("_low", "_high"))))
    with open(args.out, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return 0


def compose_reading(reading: str):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        overrides = ["experiment=fidelity", f"experiment.reading={reading}"]
        return compose(config_name="config", overrides=overrides).experiment


if __name__ == "__main__":
    sys.exit(main())
