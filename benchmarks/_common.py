"""Shared helpers of the benchmark scripts: machine description, interleaved timing, tables.

Timings on a shared 2-core machine are noisy, so every comparison is measured side by side in
one run: the candidates of a cell are timed in turn, ``repeat`` rounds, and each reports the
median of its rounds (a slow neighbour process then slows every candidate of a round alike).
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as `python benchmarks/bench_x.py` from a checkout
    sys.path.insert(0, str(ROOT))


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict[str, Any]:
    """What a result depends on: CPU, cores, library versions, kernels, load, date."""
    import numpy
    import torch

    from lazyq_torch import native
    from lazyq_torch.matchers import kernels

    info: dict[str, Any] = {
        "date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"),
        "cpu": cpu_model(),
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "numpy": numpy.__version__,
        "kernels": f"built, SIMD path {kernels.simd_path()}"
        if kernels.available()
        else f"unavailable: {native.failure()}",
        "build_flags": " ".join(native.build_flags()),
        "load_average": " ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "?",
    }
    for name in ("faiss", "scipy", "vmas"):
        try:
            module = __import__(name)
            info[name] = getattr(module, "__version__", "?")
        except ImportError:
            info[name] = "not installed"
    return info


def host_steal() -> tuple[float, float] | None:
    """(steal, total) CPU jiffies of this machine since boot (``/proc/stat``), or None off Linux.

    Steal is the time the hypervisor ran something else while this VM wanted its CPUs: on a
    shared VM it is what makes two runs of the same job differ. Take the difference of two
    readings around a run and divide to get its steal share.
    """
    try:
        with open("/proc/stat") as handle:
            fields = [float(x) for x in handle.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    return (fields[7] if len(fields) > 7 else 0.0), sum(fields[:8])


def steal_share(before: tuple[float, float] | None, after: tuple[float, float] | None) -> str:
    """The steal share of the CPU time between two :func:`host_steal` readings, e.g. ``"12%"``."""
    if before is None or after is None or after[1] <= before[1]:
        return "?"
    return f"{100 * (after[0] - before[0]) / (after[1] - before[1]):.0f}%"


def build_line() -> str:
    """The compiled kernels' SIMD path and compiler flags, for a table's caption."""
    from lazyq_torch import native
    from lazyq_torch.matchers import kernels

    if not kernels.available():
        return "kernels unavailable"
    return f"kernels: SIMD path {kernels.simd_path()}, cc {' '.join(native.build_flags())}"


def print_machine(info: dict[str, Any]) -> None:
    print("machine: " + ", ".join(f"{key}={value}" for key, value in info.items()), flush=True)


def time_once(fn: Callable[[], Any]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def interleaved(
    candidates: dict[str, Callable[[], Any]], repeat: int, warmup: bool = True, budget_s: float = 30.0
) -> dict[str, float]:
    """Median seconds per call of each candidate, timed in turn for ``repeat`` rounds.

    A candidate whose single call exceeds ``budget_s`` is timed once. Calls shorter than 20 ms
    are repeated within a round (the round's time is the mean of enough calls for ~50 ms).
    """
    inner: dict[str, int] = {}
    single: dict[str, float] = {}
    for name, fn in candidates.items():
        if warmup:
            fn()  # first calls pay one-off costs (packing, kernel build, allocator)
        first = time_once(fn)
        single[name] = first
        inner[name] = max(1, min(200, int(0.05 / max(first, 1e-6)))) if first < 0.02 else 1
    samples: dict[str, list[float]] = {name: [] for name in candidates}
    for _ in range(repeat):
        for name, fn in candidates.items():
            if single[name] > budget_s:
                if not samples[name]:
                    samples[name].append(single[name])
                continue
            start = time.perf_counter()
            for _ in range(inner[name]):
                fn()
            samples[name].append((time.perf_counter() - start) / inner[name])
    return {name: statistics.median(values) for name, values in samples.items()}


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def fmt_ms(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    ms = seconds * 1e3
    return f"{ms:.3f}" if ms < 1 else f"{ms:.2f}" if ms < 100 else f"{ms:.0f}"


def markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    if not rows:
        return "(no rows)"
    columns = list(columns or rows[0].keys())
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(str(row.get(column, "")) for column in columns) + " |")
    return "\n".join(lines)


def save_json(path: str | None, payload: dict[str, Any]) -> None:
    if path:
        Path(path).write_text(json.dumps(payload, indent=1, default=str))


def exploration_situations(n_entries: int, seed: int, arena_radius: float = 5.0, n_envs: int = 100):
    """(n_entries, 32) situations of a team exploration: real sensor data, sparse, many exact
    ties (every "nothing sensed" situation is the zero vector). 10 robots, 15 moving targets,
    random policy holding its action for ~20 steps (docs/design.md §3)."""
    from lazyq_torch.memory import explore
    from lazyq_torch.policies import RandomPolicy
    from lazyq_torch.sim import CMOMMT

    n_robots = 10
    n_steps = -(-n_entries // (n_envs * n_robots))
    sim = CMOMMT(n_envs, n_robots, 15, arena_radius=arena_radius, seed=seed)
    return explore(sim, RandomPolicy(0.05), n_steps).truncate(n_entries)
