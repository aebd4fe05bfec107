"""Exact L1 k-nearest-neighbours, k = 10: our kernel and matchers against FAISS, torch, scipy.

Grid: d in {16, 32} x N in {600, 10k, 100k, 200k} x B in {10, 300, 10k} (``--quick``: N up to
100k, B up to 300), on uniform data and on real situations of an exploration memory (sparse,
many exact ties; d = 16 is the targets ring).

Backends, all k = 10, same threads (``--threads``, default torch's):

raw searches (no tie-breaking; the targets compare these)
  kernel       ``lazyq_torch.matchers.kernels.l1_topk`` (compiled, fused selection)
  faiss        FAISS ``IndexFlat(d, METRIC_L1).search``
  torch        ``torch.cdist(p=1)`` + ``topk`` by 256 MiB blocks
  ckdtree      ``scipy.spatial.cKDTree(p=1).query`` (tree built outside the timing)

matchers (the full contract: validation, random tie-breaking with re-searches)
  m:cdist, m:cdist+kernel, m:faiss_flat, m:auto, m:auto+kernel, m:faiss_ivf (nlist 64,
  nprobe 16 as conf/matcher/faiss_ivf.yaml, trained outside the timing), m:kernel_ivf (the same
  nlist and nprobe)

faiss/kernel CPU and kernel G terms/s/core: from the process CPU time of each call (the least of
``--repeat`` calls of each, timed in turn), so per core and nearly independent of what else the
machine runs (wall-clock ratios are not, on a loaded machine); the throughput is N B d terms (a
term: one |q_j - k_j| of one query-key pair) per CPU second, to compare with the CPU's peak
(benchmarks/README.md).

Approximate (m:faiss_ivf, m:kernel_ivf): recall@10, a returned key counting as a hit when its true distance is
at most the true 10th distance (distance ties are hits).

Memory: B = 100k queries against N = 200k keys with the kernel matcher, in a fresh process:
peak RSS (a dense distance matrix alone would be 80 GB).

Usage::

    python benchmarks/bench_knn.py --quick        # ~10 min on 2 cores
    python benchmarks/bench_knn.py                # full grid, long
    python benchmarks/bench_knn.py --memory-only  # the B = 100k x N = 200k peak-RSS check
    python benchmarks/bench_knn.py --builds native x86-64-v3 x86-64 --dims 32 --n-keys 100000 --batches 300 \
        --threads 1 --repeat 11                   # the kernel of each build and FAISS, paired in one process
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import _common  # noqa: F401  (puts the checkout on sys.path)
import torch

from _common import (
    build_line,
    exploration_situations,
    fmt_ms,
    interleaved,
    machine,
    markdown_table,
    peak_rss_mb,
    print_machine,
    save_json,
)

K = 10


def uniform(n: int, dim: int, seed: int) -> torch.Tensor:
    return torch.rand((n, dim), generator=torch.Generator().manual_seed(seed))


def torch_blocked_topk(queries: torch.Tensor, keys: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    rows = max(1, (256 * 2**20) // (4 * keys.shape[0]))
    out_d, out_i = [], []
    for start in range(0, queries.shape[0], rows):
        block = torch.cdist(queries[start : start + rows], keys, p=1.0)
        values, indices = block.topk(k, dim=1, largest=False)
        out_d.append(values)
        out_i.append(indices)
    return torch.cat(out_d), torch.cat(out_i)


def cpu_seconds(fn) -> float:
    """Process CPU seconds of one call of fn (every thread's)."""
    start = time.process_time()
    fn()
    return time.process_time() - start


def recall_at_k(returned: torch.Tensor, keys: torch.Tensor, queries: torch.Tensor, k: int) -> float:
    """Share of returned keys whose true distance is <= the true k-th distance (ties are hits)."""
    from lazyq_torch.matchers import kernels

    packed = kernels.pack(keys)
    true_kth = kernels.l1_topk(queries, packed, keys.shape[0], k)[0][:, k - 1 : k]
    valid = returned >= 0
    distances = (queries[:, None, :] - keys[returned.clamp_min(0)]).abs().sum(-1)
    hits = (distances <= true_kth * (1 + 1e-6) + 1e-6) & valid
    return float(hits.sum()) / float(returned.numel())


def run_cell(kind: str, dim: int, n_keys: int, n_queries: int, pools: dict, args) -> dict:
    import faiss
    from scipy.spatial import cKDTree

    from lazyq_torch.matchers import (
        AutoMatcher,
        CdistMatcher,
        FaissFlatMatcher,
        FaissIVFMatcher,
        KernelIVFMatcher,
        kernels,
    )

    keys = pools[kind]["keys"][:n_keys, :dim].contiguous()
    queries = pools[kind]["queries"][:n_queries, :dim].contiguous()
    keys_np, queries_np = keys.numpy(), queries.numpy()
    packed = kernels.pack(keys)
    index = faiss.IndexFlat(dim, faiss.METRIC_L1)
    index.add(keys_np)
    raw = {
        "kernel": lambda: kernels.l1_topk(queries, packed, n_keys, K),
        "faiss": lambda: index.search(queries_np, K),
        "torch": lambda: torch_blocked_topk(queries, keys, K),
    }
    heavy = n_keys * n_queries * dim
    if args.ckdtree and (heavy <= args.ckdtree_limit or (kind == "real" and dim == 16)):
        tree = cKDTree(keys_np)
        raw["ckdtree"] = lambda: tree.query(queries_np, k=K, p=1, workers=args.threads)
    if heavy > args.torch_limit:
        raw.pop("torch")
    matchers = {
        "m:cdist": CdistMatcher(),
        "m:cdist+kernel": CdistMatcher(kernel=True),
        "m:faiss_flat": FaissFlatMatcher(),
        "m:auto": AutoMatcher(),
        "m:auto+kernel": AutoMatcher(kernel=True),
        "m:faiss_ivf": FaissIVFMatcher(nlist=64, nprobe=16),
        "m:kernel_ivf": KernelIVFMatcher(nlist=64, nprobe=16),
    }
    if heavy > args.torch_limit:
        matchers.pop("m:cdist")
    if args.raw_only:
        matchers = {}
    for matcher in matchers.values():
        matcher.add(keys)
    candidates = dict(raw)
    candidates.update({name: (lambda m=m: m.search(queries, K)) for name, m in matchers.items()})
    times = interleaved(candidates, repeat=args.repeat if heavy < 2e10 else 1, budget_s=args.budget)
    row = {"data": kind, "d": dim, "N": n_keys, "B": n_queries}
    row.update({name: fmt_ms(times.get(name)) for name in list(raw) + list(matchers)})
    row["faiss/kernel"] = f"{times['faiss'] / times['kernel']:.1f}x"
    cpu: dict[str, list[float]] = {"kernel": [], "faiss": []}
    for _ in range(max(1, args.repeat)):  # in turn, as the wall-clock rounds
        for name, seconds in cpu.items():
            seconds.append(cpu_seconds(raw[name]))
    row["faiss/kernel CPU"] = f"{min(cpu['faiss']) / min(cpu['kernel']):.1f}x"
    row["kernel G terms/s/core"] = f"{n_keys * n_queries * dim / min(cpu['kernel']) / 1e9:.1f}"
    if matchers:
        row["ivf recall@10"] = f"{recall_at_k(matchers['m:faiss_ivf'].search(queries, K)[1], keys, queries, K):.3f}"
        row["kernel_ivf recall@10"] = (
            f"{recall_at_k(matchers['m:kernel_ivf'].search(queries, K)[1], keys, queries, K):.3f}"
        )
    return row


def _time_builds(libraries: dict, keys: torch.Tensor, queries: torch.Tensor, repeat: int) -> dict[str, str]:
    """One cell of :func:`build_comparison`."""
    import random
    import statistics

    import faiss

    from lazyq_torch.matchers import kernels

    (n_keys, dim), n_queries = keys.shape, queries.shape[0]
    packed, nblocks = kernels.pack(keys), -(-n_keys // kernels.LANES)
    out_d, out_i = torch.empty(n_queries, K), torch.empty(n_queries, K, dtype=torch.int64)

    def search(lib) -> tuple[torch.Tensor, torch.Tensor]:
        lib.lq_l1_topk(
            queries.data_ptr(),
            n_queries,
            dim,
            packed.data_ptr(),
            n_keys,
            0,
            nblocks,
            K,
            out_d.data_ptr(),
            out_i.data_ptr(),
        )
        return out_d.clone(), out_i.clone()

    results = [search(lib) for lib in libraries.values()]
    assert all(torch.equal(r[0], results[0][0]) and torch.equal(r[1], results[0][1]) for r in results)
    index = faiss.IndexFlat(dim, faiss.METRIC_L1)
    index.add(keys.numpy())
    calls = {name: (lambda lib=lib: search(lib)) for name, lib in libraries.items()}
    calls["faiss"] = lambda: index.search(queries.numpy(), K)
    seconds: dict[str, list[float]] = {name: [] for name in calls}
    order, shuffle = list(calls), random.Random(0).shuffle
    for _ in range(repeat):
        shuffle(order)
        for name in order:
            seconds[name].append(cpu_seconds(calls[name]))
    first, row = next(iter(libraries)), {}
    for name, values in seconds.items():
        ratio = statistics.median(a / b for a, b in zip(seconds[first], values))
        row[name] = f"{min(values) * 1e3:.1f} ms ({ratio:.2f}x)"
    for name in libraries:
        row[f"faiss/{name.split()[0]}"] = f"{min(seconds['faiss']) / min(seconds[name]):.1f}x"
        row[f"G terms/s/core {name.split()[0]}"] = f"{n_keys * n_queries * dim / min(seconds[name]) / 1e9:.1f}"
    return row


def build_comparison(args, pools: dict) -> list[dict]:
    """The raw kernel (``lq_l1_topk``) of each ``--builds`` setting of ``LAZYQ_MARCH`` (each
    library built as the loader builds it, ``native.build_flags``) and FAISS, in one process:
    every candidate's call in turn (in a shuffled order each round), process CPU time, the least
    and the median of the per-round ratios to the first build."""
    import os

    from lazyq_torch import native
    from lazyq_torch.matchers import kernels

    libraries = {}
    saved = os.environ.get("LAZYQ_MARCH")
    try:
        for march in args.builds:
            os.environ["LAZYQ_MARCH"] = march
            lib = native.compile_library([kernels.CSRC / "knn.c"], "lazyq_knn", [native.CSRC, kernels.CSRC])
            native.declare(lib, kernels.SIGNATURES)
            libraries[f"{march} ({lib.lq_simd_path().decode()})"] = lib
    finally:
        if saved is None:
            os.environ.pop("LAZYQ_MARCH", None)
        else:
            os.environ["LAZYQ_MARCH"] = saved
    rows = []
    for kind in args.data:
        for dim in args.dims:
            for n_keys in args.n_keys or [100_000]:
                for n_queries in args.batches or [300]:
                    keys = pools[kind]["keys"][:n_keys, :dim].contiguous()
                    queries = pools[kind]["queries"][:n_queries, :dim].contiguous()
                    row = {"data": kind, "d": dim, "N": n_keys, "B": n_queries}
                    row.update(_time_builds(libraries, keys, queries, args.repeat))
                    rows.append(row)
                    print(markdown_table([row]).splitlines()[-1], flush=True)
    print(
        f"\nprocess CPU ms per search, the least of {args.repeat} rounds (each: every candidate once, shuffled), and "
        f"in parentheses the median per-round speed relative to {next(iter(libraries))}; 1 thread; the same results "
        f"bit for bit"
    )
    print(markdown_table(rows))
    return rows


def memory_check(args) -> None:
    """One search of B = 100k queries against N = 200k keys; print peak RSS and time."""
    from lazyq_torch.matchers import CdistMatcher

    memory = exploration_situations(300_000, seed=11)
    keys, queries = memory.situations[:200_000].contiguous(), memory.situations[200_000:].contiguous()
    del memory
    before = peak_rss_mb()
    matcher = CdistMatcher(kernel=True)
    matcher.add(keys)
    start = time.perf_counter()
    distances, indices = matcher.search(queries, K)
    seconds = time.perf_counter() - start
    print(
        f"memory-check: B={queries.shape[0]} N={keys.shape[0]} d=32 k={K} kernel matcher {seconds:.1f} s, "
        f"peak RSS {peak_rss_mb():.0f} MiB (after data {before:.0f} MiB); a dense B x N float32 matrix would be "
        f"{queries.shape[0] * keys.shape[0] * 4 / 2**30:.0f} GiB",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="N up to 100k, B up to 300")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="torch and FAISS threads (default: torch's)")
    parser.add_argument("--budget", type=float, default=20.0, help="calls longer than this are timed once")
    parser.add_argument("--no-ckdtree", dest="ckdtree", action="store_false")
    parser.add_argument("--ckdtree-limit", type=float, default=2e9, help="skip cKDTree above N*B*d (but real d=16)")
    parser.add_argument("--torch-limit", type=float, default=7e10, help="skip torch cdist above N*B*d")
    parser.add_argument("--memory-only", action="store_true")
    parser.add_argument("--no-memory", dest="memory", action="store_false")
    parser.add_argument("--json", default=None, help="also write the results here")
    parser.add_argument("--data", nargs="*", choices=["uniform", "real"], default=["uniform", "real"])
    parser.add_argument("--dims", nargs="*", type=int, choices=[16, 32], default=[16, 32])
    parser.add_argument("--n-keys", nargs="*", type=int, default=None, help="N values (default: the grid's)")
    parser.add_argument("--batches", nargs="*", type=int, default=None, help="B values (default: the grid's)")
    parser.add_argument("--raw-only", action="store_true", help="only the raw searches (kernel, faiss, torch, ...)")
    parser.add_argument(
        "--builds",
        nargs="*",
        default=None,
        help="instead of the grid: the raw kernel of each of these LAZYQ_MARCH builds and FAISS in one "
        "process, in process CPU time (e.g. native x86-64-v3 x86-64)",
    )
    args = parser.parse_args()

    import faiss

    if args.threads:
        torch.set_num_threads(args.threads)
    args.threads = torch.get_num_threads()
    faiss.omp_set_num_threads(args.threads)
    if args.memory_only:
        memory_check(args)
        return
    info = machine()
    print_machine(info)
    sizes_n = [600, 10_000, 100_000] if args.quick else [600, 10_000, 100_000, 200_000]
    sizes_b = [10, 300] if args.quick else [10, 300, 10_000]
    sizes_n, sizes_b = args.n_keys or sizes_n, args.batches or sizes_b
    real = exploration_situations(max(sizes_n) + max(sizes_b), seed=7).situations
    pools = {
        "uniform": {"keys": uniform(max(sizes_n), 32, 0), "queries": uniform(max(sizes_b), 32, 1)},
        "real": {"keys": real[: max(sizes_n)], "queries": real[max(sizes_n) :]},
    }
    zero = float((pools["real"]["keys"] == 0).all(dim=1).float().mean())
    print(f"real data: {zero:.0%} of the keys are all-zero situations", flush=True)
    if args.builds:
        save_json(args.json, {"machine": info, "builds": build_comparison(args, pools)})
        return
    rows = []
    for kind in args.data:
        for dim in args.dims:
            for n_keys in sizes_n:
                for n_queries in sizes_b:
                    row = run_cell(kind, dim, n_keys, n_queries, pools, args)
                    rows.append(row)
                    print(markdown_table([row]).splitlines()[-1], flush=True)
    print()
    print(
        f"k = {K}, milliseconds per search (median of {args.repeat} interleaved rounds), "
        f"{args.threads} threads; faiss/kernel = speed-up of the kernel over FAISS flat (CPU: in process CPU "
        f"time); {build_line()}"
    )
    print(markdown_table(rows))
    if args.memory:
        print()
        result = subprocess.run(
            [sys.executable, __file__, "--memory-only", "--threads", str(args.threads)], capture_output=True, text=True
        )
        print(result.stdout.strip() or result.stderr[-2000:])
    save_json(args.json, {"machine": info, "rows": rows})


if __name__ == "__main__":
    main()
