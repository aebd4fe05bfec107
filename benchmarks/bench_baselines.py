"""The hand-written baselines against the simulator step: per-step cost, side by side in one run.

For each world size, in one run and interleaved (``_common.interleaved``: the median of
``--repeat`` rounds, each candidate timed in turn):

sim.step          ``CMOMMT.step`` with constant actions (the compiled simulator)
CoG old / new     ``CenterOfGravityPolicy.act_torch`` (the torch formulas, the reference) /
                  ``CenterOfGravityPolicy.act`` (the compiled kernel on CPU)
A-CMOMMT old/new  the same for ``ACMOMMTPolicy``

Sizes (M = 15 targets, arena radius 5, sensor range 1):

* E = 1000, R = 10: 10,000 robots in small teams (the size the compiled baselines were made for);
* E = 10, R = 1000: 10,000 robots in large teams (the torch A-CMOMMT builds (E, R, R, M)
  tensors: 150 M elements here);
* E = 45, R = 30: the largest cell of ``experiment=fig6_8`` (9 radii x 5 runs batched).

The world is first advanced 20 steps under each policy (so the robots sense what that policy
makes them sense), then that state is timed; every new action is checked to equal the old one
bit for bit before timing. Ratios: new / sim.step (target: <= 2) and old / new.

Usage::

    python benchmarks/bench_baselines.py [--repeat 5] [--threads N] [--sizes 1000x10 10x1000 45x30]
"""

from __future__ import annotations

import argparse

import _common  # noqa: F401
import torch

from _common import build_line, fmt_ms, interleaved, machine, markdown_table, print_machine, save_json

M = 15


def world(n_envs: int, n_robots: int, policy, warm_steps: int = 20):
    """A world of the size advanced ``warm_steps`` under ``policy`` (the kernel path)."""
    from lazyq_torch.sim import CMOMMT

    sim = CMOMMT(n_envs, n_robots, M, arena_radius=5.0, seed=0)
    situations = sim.reset()
    for _ in range(warm_steps):
        situations = sim.step(policy.act(situations, sim)).situations
    return sim, situations


def measure(n_envs: int, n_robots: int, repeat: int) -> dict[str, float]:
    from lazyq_torch.policies import ACMOMMTPolicy, CenterOfGravityPolicy

    candidates = {}
    for name, make in (("cog", CenterOfGravityPolicy), ("acmommt", ACMOMMTPolicy)):
        sim, situations = world(n_envs, n_robots, make())
        new, old = make(), make()
        assert torch.equal(new.act(situations, sim), old.act_torch(situations, sim)), f"{name}: actions differ"
        candidates[f"{name} new"] = lambda p=new, s=sim, x=situations: p.act(x, s)
        candidates[f"{name} old"] = lambda p=old, s=sim, x=situations: p.act_torch(x, s)
    stepped, situations = world(n_envs, n_robots, CenterOfGravityPolicy())  # its own copy: stepping moves it
    actions = CenterOfGravityPolicy().act(situations, stepped)
    candidates["sim.step"] = lambda: stepped.step(actions)
    order = ["sim.step", "cog new", "cog old", "acmommt new", "acmommt old"]
    return interleaved({key: candidates[key] for key in order}, repeat=repeat)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=5, help="interleaved rounds; the median is reported")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--sizes", nargs="*", default=["1000x10", "10x1000", "45x30"], help="E x R")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    info = machine()
    print_machine(info)
    rows = []
    for size in args.sizes:
        n_envs, n_robots = (int(x) for x in size.lower().split("x"))
        t = measure(n_envs, n_robots, args.repeat)
        step = t["sim.step"]
        rows.append(
            {
                "E x R (robots)": f"{n_envs} x {n_robots} ({n_envs * n_robots:,})",
                "sim.step (ms)": fmt_ms(step),
                "CoG old (ms)": fmt_ms(t["cog old"]),
                "CoG new (ms)": fmt_ms(t["cog new"]),
                "CoG new / step": f"{t['cog new'] / step:.2f}",
                "CoG old / new": f"{t['cog old'] / t['cog new']:.0f}x",
                "A-CMOMMT old (ms)": fmt_ms(t["acmommt old"]),
                "A-CMOMMT new (ms)": fmt_ms(t["acmommt new"]),
                "A-CMOMMT new / step": f"{t['acmommt new'] / step:.2f}",
                "A-CMOMMT old / new": f"{t['acmommt old'] / t['acmommt new']:.0f}x",
            }
        )
        print(markdown_table([rows[-1]]).splitlines()[-1], flush=True)
    print()
    print(
        f"M = {M}, per step (one act or one step); {torch.get_num_threads()} torch threads; median of "
        f"{args.repeat} interleaved rounds; {build_line()}; old = act_torch (torch formulas), new = act"
    )
    print(markdown_table(rows))
    save_json(args.json, {"machine": info, "rows": rows})


if __name__ == "__main__":
    main()
