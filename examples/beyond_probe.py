"""Quick paired probes of lazy variants on the Fig. 9 setting (docs/beyond.md, "How the variants were found").

Each run r explores the memory of ``experiment=fig9`` / ``experiment=beyond`` kind (one robot among
15..25 static targets in a radius-1.5 arena, random policy with 5% change, 900 entries, seed
1000 + r) and tests center-of-gravity and every variant on world r (10 robots, 10 moving
targets, radius 5, 1000 steps). It prints each policy's mean and its paired difference to
center-of-gravity (mean +/- standard error over runs): a few runs tell a promising variant from a
hopeless one in minutes, before the full study (``lazyq experiment=beyond``) judges it.

    python examples/beyond_probe.py --runs 8 \\
        --variant '{}' --variant '{"ring_smoothing": 2.0, "utility": "count", "aggregator": "mean"}'

Each ``--variant`` is a JSON object of :class:`~lazyq_torch.policies.LazyQPolicy`
keyword arguments (``{}`` is the paper's rule).
"""

from __future__ import annotations

import argparse
import json

import torch

from lazyq_torch.experiments.runner import rollout
from lazyq_torch.memory import explore
from lazyq_torch.policies import CenterOfGravityPolicy, RandomPolicy
from lazyq_torch.policies import LazyQPolicy
from lazyq_torch.sim import CMOMMT


def fig9_memory(run: int, n_entries: int = 900):
    """The single-robot exploration memory of run ``run`` (conf/memory/single_robot.yaml)."""
    seed = 1000 + run
    n_targets = int(torch.randint(15, 26, (1,), generator=torch.Generator().manual_seed(seed)))
    sim = CMOMMT(1, 1, n_targets, arena_radius=1.5, static_targets=True, seed=seed)
    return explore(sim, RandomPolicy(p_change=0.05), n_entries)


def probe(variants: list[dict], n_runs: int, n_steps: int = 1000, seed: int = 7) -> dict[str, list[float]]:
    """Performance per run of center-of-gravity and of each variant, on the same worlds."""
    results: dict[str, list[float]] = {"center_of_gravity": []}
    for run in range(n_runs):
        world = CMOMMT(1, 10, 10, arena_radius=5.0, seed=seed, env_offset=run)
        cog = rollout(world, CenterOfGravityPolicy(), n_steps, seed=seed).performance
        results["center_of_gravity"].append(float(cog[0]))
        memory = fig9_memory(run)
        for options in variants:
            policy = LazyQPolicy(memory, **options)
            performance = rollout(world, policy, n_steps, seed=seed).performance
            results.setdefault(json.dumps(options, sort_keys=True), []).append(float(performance[0]))
        print(f"run {run}: " + ", ".join(f"{v[-1]:.3f}" for v in results.values()), flush=True)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument(
        "--variant",
        action="append",
        type=json.loads,
        default=None,
        help="JSON keyword arguments of LazyQPolicy (repeatable)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = probe(args.variant or [{}], args.runs, args.steps)
    reference = torch.tensor(results["center_of_gravity"])
    print(f"\n| policy | mean | paired difference to center-of-gravity (+/- s.e., {args.runs} runs) |\n|---|---|---|")
    for name, values in results.items():
        diff = torch.tensor(values) - reference
        se = float(diff.std() / len(diff) ** 0.5) if len(diff) > 1 else float("nan")
        print(f"| {name} | {sum(values) / len(values):.3f} | {float(diff.mean()):+.3f} +/- {se:.3f} |")


if __name__ == "__main__":
    main()
