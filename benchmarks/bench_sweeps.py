"""Wall time of the long experiments: the Fig. 11 sweep and Fig. 4's coherence at 200,000 entries.

fig11     the whole app job ``python -m lazyq_torch experiment=fig11`` (both learners, 1..30 robots x
          radius 1..9, 5 runs x 600 steps, 15 targets; memories explored, tables and figures
          written), wall time of the subprocess. ``--quick``: robots [1, 10, 30], 2 runs x 200
          steps, and beside it the same job with the kernels off in one process.
coherence ``lazyq_torch.coherence.coherence`` of a 200,000-entry memory (``--quick``: 50,000) of the
          Fig. 4 kind (one robot, static targets, radius 1.5, random policy holding its action
          ~20 steps; explored as 100 independent one-robot worlds, exploration not timed), set
          sizes 1..10, exact (the compiled kernel: ``CdistMatcher(kernel=True)``) and approximate
          (``FaissIVFMatcher``, ``--nlist`` / ``--nprobe``; ``KernelIVFMatcher``, ``--kernel-nlist`` /
          ``--kernel-nprobe``), training included, with each approximate search's recall@10 on
          ``--recall-sample`` entries (distance ties count as hits) and the largest difference
          between its coherence table and the exact one.

Usage::

    python benchmarks/bench_sweeps.py [--quick] [--skip fig11|coherence] [--compare-ref REF --rounds 2]

Each fig11 row also gives the job's CPU time and the host's steal share during it (the time
this VM's CPUs were held by other guests): on a shared VM the same job takes longer when the
host is busy, so ratios against ``--compare-ref`` (timed alternately) are what to compare.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401
import torch

from _common import ROOT, host_steal, machine, markdown_table, print_machine, save_json, steal_share


def fig11(quick: bool, extra: list[str], torch_only: bool = False, checkout: Path = ROOT, label: str = "") -> dict:
    """Wall time of the fig11 job; ``torch_only``: kernels off and one process (as before them);
    ``checkout``: run the package of another checkout (a worktree of ``--compare-ref``)."""
    overrides = ["experiment=fig11", "tensorboard=false", "progress=false"]
    env = dict(os.environ)
    if checkout != ROOT:
        env["PYTHONPATH"] = str(checkout) + os.pathsep + env.get("PYTHONPATH", "")
    if torch_only:
        env.update(LAZYQ_KERNELS="0", LAZYQ_SWEEP_WORKERS="1")
    if quick:
        overrides += ["experiment.robots=[1,10,30]", "experiment.n_runs=2", "experiment.n_steps=200"]
    with tempfile.TemporaryDirectory() as out:
        command = [sys.executable, "-m", "lazyq_torch", *overrides, *extra, f"hydra.run.dir={out}"]
        steal, children = host_steal(), resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        result = subprocess.run(command, cwd=checkout, capture_output=True, text=True, env=env)
        seconds = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - children.ru_utime) + (after.ru_stime - children.ru_stime)
        stolen = steal_share(steal, host_steal())
    if result.returncode != 0:
        raise RuntimeError(f"fig11 failed:\n{result.stderr[-3000:]}")
    inner = re.search(r"outputs in .* \(([\d.]+) s\)", result.stdout)
    prefix = "LAZYQ_KERNELS=0 LAZYQ_SWEEP_WORKERS=1 " if torch_only else ""
    return {
        "experiment": "fig11"
        + (" (quick)" if quick else "")
        + (", torch only, 1 process" if torch_only else "")
        + label,
        "command": prefix + "python -m lazyq_torch " + " ".join(overrides + extra),
        "wall (s)": f"{seconds:.1f}",
        "job (s)": inner.group(1) if inner else "?",
        "CPU (s)": f"{cpu:.1f}",
        "host steal": stolen,
    }


def fig4_memory(n_entries: int, seed: int = 0):
    from lazyq_torch.memory import explore
    from lazyq_torch.policies import RandomPolicy
    from lazyq_torch.sim import CMOMMT

    n_envs = 100
    n_targets = int(torch.randint(15, 26, (1,), generator=torch.Generator().manual_seed(seed)))
    sim = CMOMMT(n_envs, 1, n_targets, arena_radius=1.5, static_targets=True, seed=seed)
    return explore(sim, RandomPolicy(0.05), -(-n_entries // n_envs)).truncate(n_entries)


def neighbour_recall(memory, matcher, sample: int, k: int = 10) -> float:
    """recall@k of ``matcher`` (already filled with the keys) on ``sample`` memory entries."""
    from lazyq_torch.matchers import kernels

    keys = memory.keys(1.0)
    rows = torch.randperm(keys.shape[0], generator=torch.Generator().manual_seed(0))[:sample]
    queries = keys[rows]
    true_kth = kernels.l1_topk(queries, kernels.pack(keys), keys.shape[0], k)[0][:, k - 1 : k]
    _, returned = matcher.search(queries, k)
    distances = (queries[:, None, :] - keys[returned.clamp_min(0)]).abs().sum(-1)
    hits = (distances <= true_kth * (1 + 1e-6) + 1e-6) & (returned >= 0)
    return float(hits.float().mean())


def coherence_rows(
    quick: bool, nlist: int, nprobe: int, recall_sample: int, kernel_nlist: int = 2048, kernel_nprobe: int = 48
) -> list[dict]:
    from lazyq_torch.coherence import coherence
    from lazyq_torch.matchers import CdistMatcher, FaissIVFMatcher, KernelIVFMatcher

    n_entries = 50_000 if quick else 200_000
    start = time.perf_counter()
    memory = fig4_memory(n_entries)
    explore_s = time.perf_counter() - start
    fractions = memory.utility_fractions()
    zero = float((memory.situations == 0).all(dim=1).float().mean())
    print(
        f"fig4 memory: {n_entries} entries explored in {explore_s:.0f} s; p+/p0/p- = "
        f"{fractions['positive']:.3f}/{fractions['null']:.3f}/{fractions['negative']:.3f}; "
        f"{zero:.0%} nothing-sensed situations",
        flush=True,
    )
    rows, exact = [], None
    for name, matcher in (
        ("exact: kernel", CdistMatcher(kernel=True)),
        (f"approximate: faiss_ivf nlist={nlist} nprobe={nprobe}", FaissIVFMatcher(nlist, nprobe)),
        (
            f"approximate: kernel_ivf nlist={kernel_nlist} nprobe={kernel_nprobe}",
            KernelIVFMatcher(kernel_nlist, kernel_nprobe),
        ),
    ):
        start = time.perf_counter()
        table = coherence(memory, range(1, 11), matcher=matcher, seed=0)
        seconds = time.perf_counter() - start
        gap = "-"
        if exact is None:
            exact, recall = table, 1.0
        else:
            recall = neighbour_recall(memory, matcher, recall_sample)
            gap = f"{max(abs(a - b) for c in ('positive', 'null', 'negative') for a, b in zip(exact[c], table[c])):.4f}"
        rows.append(
            {
                "experiment": f"fig4 coherence, {n_entries} entries",
                "matcher": name,
                "time (s)": f"{seconds:.1f}",
                "recall@10": f"{recall:.3f}",
                "max abs(exact - approximate) class fraction": gap,
            }
        )
        print(markdown_table([rows[-1]]).splitlines()[-1], flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--skip", choices=["fig11", "coherence"], action="append", default=[])
    parser.add_argument("--nlist", type=int, default=1024)
    parser.add_argument("--nprobe", type=int, default=16)
    parser.add_argument("--kernel-nlist", type=int, default=2048, help="nlist of the KernelIVFMatcher row")
    parser.add_argument("--kernel-nprobe", type=int, default=48, help="nprobe of the KernelIVFMatcher row")
    parser.add_argument("--recall-sample", type=int, default=2000)
    parser.add_argument("--fig11-args", nargs="*", default=[], help="extra Hydra overrides for the fig11 job")
    parser.add_argument(
        "--compare-ref",
        default=None,
        help="also time the fig11 job of this git ref (a temporary worktree), alternating",
    )
    parser.add_argument(
        "--rounds", type=int, default=1, help="fig11 runs per checkout (alternating with --compare-ref)"
    )
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    info = machine()
    print_machine(info)
    rows = []
    if "fig11" not in args.skip:
        with contextlib.ExitStack() as stack:
            checkouts = [(ROOT, "")]
            if args.compare_ref:
                worktree = Path(stack.enter_context(tempfile.TemporaryDirectory())) / "ref"
                subprocess.run(
                    ["git", "worktree", "add", "--detach", str(worktree), args.compare_ref],
                    cwd=ROOT,
                    check=True,
                    capture_output=True,
                )
                stack.callback(
                    subprocess.run,
                    ["git", "worktree", "remove", "--force", str(worktree)],
                    cwd=ROOT,
                    capture_output=True,
                )
                checkouts.append((worktree, f" at {args.compare_ref}"))
            for round_ in range(args.rounds):
                for checkout, label in checkouts:
                    rows.append(
                        fig11(
                            args.quick,
                            args.fig11_args,
                            checkout=checkout,
                            label=label + (f", round {round_ + 1}" if args.rounds > 1 else ""),
                        )
                    )
                    print(markdown_table([rows[-1]]), flush=True)
        if args.quick:  # side by side: the same job with torch only, in one process
            rows.append(fig11(args.quick, args.fig11_args, torch_only=True))
            print(markdown_table([rows[-1]]).splitlines()[-1], flush=True)
    if "coherence" not in args.skip:
        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", torch.get_num_threads())))
        rows += coherence_rows(
            args.quick, args.nlist, args.nprobe, args.recall_sample, args.kernel_nlist, args.kernel_nprobe
        )
    for group in (
        [r for r in rows if r["experiment"].startswith("fig11")],
        [r for r in rows if not r["experiment"].startswith("fig11")],
    ):
        if group:
            print()
            print(markdown_table(group))
    save_json(args.json, {"machine": info, "rows": rows})


if __name__ == "__main__":
    main()
