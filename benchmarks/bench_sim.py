"""Simulator throughput: robot-steps per second with situations computed.

E in {1, 100, 1000, 10000} environments, R = 10 robots, M = 15 targets, random actions. Side
by side in one run:

ours       ``lazyq_torch.sim.CMOMMT(E, 10, 15).step`` (returns the (E, R, 32) situations)
torch      the same with the compiled kernels off (``LAZYQ_KERNELS=0``): the torch path
loop       ``benchmarks/reference_numpy_sim.py``: one environment at a time, numpy state,
           Python loops over robots and targets (a direct reading of the paper); its cost per
           environment does not depend on E, so above ``--loop-envs`` environments it is timed on
           that many and scaled (marked "scaled")
vmas       VMAS ``discovery`` (``vmas.make_env("discovery", num_envs=E, device="cpu",
           n_agents=10, n_targets=15, use_agent_lidar=True, n_lidar_rays_entities=16,
           n_lidar_rays_agents=16)``: 16-ray lidars for targets and agents, like our two
           16-sector rings; VMAS also integrates physics and collisions, which CMOMMT has not)

Usage::

    python benchmarks/bench_sim.py [--steps 20] [--threads N] [--no-vmas]
"""

from __future__ import annotations

import argparse
import time

import _common  # noqa: F401
import numpy as np
import torch

from _common import machine, markdown_table, print_machine, save_json
from reference_numpy_sim import ReferenceCMOMMT

R, M = 10, 15


def time_ours(n_envs: int, steps: int, kernels: bool = True) -> float:
    from lazyq_torch import native

    native.set_enabled(kernels)
    try:
        return _time_ours(n_envs, steps)
    finally:
        native.set_enabled(True)


def _time_ours(n_envs: int, steps: int) -> float:
    from lazyq_torch.sim import CMOMMT

    sim = CMOMMT(n_envs, R, M, seed=0)
    sim.reset()
    actions = torch.rand(n_envs, R, 2) * torch.tensor([2.0, 1.0]) - torch.tensor([1.0, 0.0])
    for _ in range(3):
        sim.step(actions)
    start = time.perf_counter()
    for _ in range(steps):
        result = sim.step(actions)
    assert result.situations.shape == (n_envs, R, 32)
    return (time.perf_counter() - start) / steps


def time_loop(n_envs: int, steps: int) -> float:
    envs = [ReferenceCMOMMT(R, M, seed=e) for e in range(n_envs)]
    for env in envs:
        env.reset()
    actions = np.random.default_rng(0).random((R, 2)) * [2.0, 1.0] - [1.0, 0.0]
    start = time.perf_counter()
    for _ in range(steps):
        for env in envs:
            env.step(actions)
    return (time.perf_counter() - start) / steps


def time_vmas(n_envs: int, steps: int) -> float:
    import vmas

    env = vmas.make_env(
        "discovery",
        num_envs=n_envs,
        device="cpu",
        continuous_actions=True,
        seed=0,
        n_agents=R,
        n_targets=M,
        use_agent_lidar=True,
        n_lidar_rays_entities=16,
        n_lidar_rays_agents=16,
    )
    env.reset()
    actions = [torch.rand(n_envs, 2) * 2 - 1 for _ in range(R)]
    env.step(actions)
    start = time.perf_counter()
    for _ in range(steps):
        observations, _, _, _ = env.step(actions)
    assert len(observations) == R
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20, help="timed steps of ours (others: fewer when slow)")
    parser.add_argument("--repeat", type=int, default=3, help="interleaved rounds; the median is reported")
    parser.add_argument("--loop-envs", type=int, default=50)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--no-vmas", dest="vmas", action="store_false")
    parser.add_argument("--envs", type=int, nargs="*", default=[1, 100, 1000, 10000])
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    info = machine()
    print_machine(info)
    rows = []
    for n_envs in args.envs:
        loop_envs = min(n_envs, args.loop_envs)
        samples = {"ours": [], "torch": [], "loop": [], "vmas": []}
        for _ in range(args.repeat):
            steps = args.steps if n_envs < 10_000 else max(3, args.steps // 4)
            samples["ours"].append(time_ours(n_envs, steps))
            samples["torch"].append(time_ours(n_envs, max(2, steps // 2), kernels=False))
            samples["loop"].append(time_loop(loop_envs, 2) * n_envs / loop_envs)
            if args.vmas:
                samples["vmas"].append(time_vmas(n_envs, 2 if n_envs >= 1000 else 5))
        per_step = {name: float(np.median(values)) for name, values in samples.items() if values}
        robot_steps = {name: n_envs * R / seconds for name, seconds in per_step.items()}
        row = {
            "E": n_envs,
            "ours (robot-steps/s)": f"{robot_steps['ours']:,.0f}",
            "ours step (ms)": f"{per_step['ours'] * 1e3:.2f}",
            "torch path (robot-steps/s)": f"{robot_steps['torch']:,.0f}",
            "loop (robot-steps/s)": f"{robot_steps['loop']:,.0f}" + (" (scaled)" if loop_envs < n_envs else ""),
            "ours / loop": f"{robot_steps['ours'] / robot_steps['loop']:.0f}x",
        }
        if args.vmas:
            row["vmas (robot-steps/s)"] = f"{robot_steps['vmas']:,.0f}"
            row["ours / vmas"] = f"{robot_steps['ours'] / robot_steps['vmas']:.0f}x"
        rows.append(row)
        print(markdown_table([row]).splitlines()[-1], flush=True)
    print()
    print(
        f"R = {R}, M = {M}, situations computed every step; {torch.get_num_threads()} torch threads; "
        f"median of {args.repeat} interleaved rounds"
    )
    print(markdown_table(rows))
    save_json(args.json, {"machine": info, "rows": rows})


if __name__ == "__main__":
    main()
