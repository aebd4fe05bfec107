"""The whole paper in one command: every figure's job, its wall time, and its tables against the committed ones.

Runs the README's command ::

    lazyq -m hydra/launcher=local experiment=fig2,fig3,fig4,fig6_8,fig9,fig10,fig11 derive_seed=false

(``derive_seed=false``: every job keeps the base seed, as the single runs that made ``results/``
did; the local launcher runs two jobs at a time, each with one torch thread; one figure runs as
the single job ``lazyq experiment=<figure>``) into a temporary directory, and prints the wall
time of the whole run, each job's time as the
app logged it, and for each figure whose tables are committed under ``results/<figure>/`` whether
its ``results.csv`` (and the other tables there) are bit-identical to them (md5).

Usage::

    python benchmarks/bench_paper.py [--figures fig3 fig9 ...] [--n-jobs 2] [--keep DIR]
    python benchmarks/bench_paper.py --figures beyond    # one job (lazyq experiment=beyond), timed the same way
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common  # noqa: F401

from _common import ROOT, host_steal, machine, markdown_table, print_machine, save_json, steal_share

FIGURES = ["fig2", "fig3", "fig4", "fig6_8", "fig9", "fig10", "fig11"]
EXTRA = ["beyond"]  # not a figure of the paper, timed on request: --figures beyond
TABLES = ["results.csv", "summary.csv", "memories.csv", "fractions.csv"]


def md5(path: Path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest()


def job_seconds(job_dir: Path) -> str:
    """The job time the app recorded (``done.json``'s seconds), else '-'."""
    done = job_dir / "done.json"
    return f"{json.loads(done.read_text())['seconds']:.1f}" if done.exists() else "-"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--figures", nargs="+", default=FIGURES, choices=FIGURES + EXTRA)
    parser.add_argument("--n-jobs", type=int, default=2, help="jobs at a time (hydra.launcher.n_jobs)")
    parser.add_argument("--keep", default=None, help="keep the sweep directory here")
    parser.add_argument("--matcher", default=None, help="override the matcher group for every job")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    info = machine()
    print_machine(info)
    out = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="lazyq_paper_"))
    matcher = [f"matcher={args.matcher}"] if args.matcher else []
    if len(args.figures) == 1:  # one job, run as a user runs it (its sweeps on worker processes)
        command = [
            sys.executable,
            "-m",
            "lazyq_torch",
            f"experiment={args.figures[0]}",
            *matcher,
            "progress=false",
            f"hydra.run.dir={out / args.figures[0]}",
        ]
    else:
        command = [
            sys.executable,
            "-m",
            "lazyq_torch",
            "-m",
            "hydra/launcher=local",
            f"hydra.launcher.n_jobs={args.n_jobs}",
            f"experiment={','.join(args.figures)}",
            *matcher,
            "derive_seed=false",
            "progress=false",
            f"hydra.sweep.dir={out}",
            "hydra.sweep.subdir=${experiment.name}",
        ]
    print("$", " ".join(command[2:]).replace("$", "\\$"), flush=True)
    steal, children = host_steal(), resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, env=dict(os.environ))
    seconds = time.perf_counter() - start
    used = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (used.ru_utime - children.ru_utime) + (used.ru_stime - children.ru_stime)
    if result.returncode != 0:
        print(result.stdout[-3000:], result.stderr[-3000:], sep="\n")
        raise SystemExit(f"the multirun failed (exit {result.returncode})")
    rows, identical = [], True
    for figure in args.figures:
        job, committed = out / figure, ROOT / "results" / figure
        row = {"figure": figure, "job time (s)": job_seconds(job)}
        if committed.is_dir():
            same = []
            for table in TABLES:
                if (committed / table).exists():
                    ok = (job / table).exists() and md5(job / table) == md5(committed / table)
                    same.append(f"{table} {'same' if ok else 'DIFFERS'}")
                    identical &= ok
            row["tables vs results/"] = ", ".join(same)
        else:
            row["tables vs results/"] = "(none committed: the figure only, docs/img)"
        rows.append(row)
    print()
    jobs = "one job" if len(args.figures) == 1 else f"{args.n_jobs} jobs at a time"
    print(f"whole run: {seconds:.1f} s wall, {cpu:.1f} s CPU, {jobs}, host steal {steal_share(steal, host_steal())}")
    print(markdown_table(rows))
    print("every committed table bit-identical" if identical else "some committed tables differ (see above)")
    save_json(
        args.json, {"machine": info, "seconds": seconds, "cpu_seconds": cpu, "rows": rows, "identical": identical}
    )
    if not args.keep:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
