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

kernel G terms/s/core: the raw kernel's throughput, N B d terms (a term: one |q_j - k_j| of one
query-key pair) over the process CPU time of its call (the fastest of ``--repeat`` calls), so
per core and whatever else the machine runs; compare it with the CPU's peak (benchmarks/README.md).

Approximate (m:faiss_ivf, m:kernel_ivf): recall@10, a returned key counting as a hit when its true distance is
at most the true 10th distance (distance ties are hits).

Memory: B = 100k queries against N = 200k keys with the kernel matcher, in a fresh process:
peak RSS (a dense distance matrix alone would be 80 GB).

Usage::

    python benchmarks/bench_knn.py --quick        # ~10 min on 2 cores
    python benchmarks/bench_knn.py                # full grid, long
    python benchmarks/bench_knn.py --memory-only  # the B = 100k x N = 200k peak-RSS check
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import _common  # noqa: F401  (puts the checkout on sys.path)
import numpy as np
import torch

from _common import build_line, exploration_situations, fmt_ms, interleaved, machine, markdown_table, \
    peak_rss_mb, print_machine, save_json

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

    from lazyq_torch.matchers import AutoMatcher, CdistMatcher, FaissFlatMatcher, FaissIVFMatcher, KernelIVFMatcher, kernels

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
    cpu = min(cpu_seconds(raw["kernel"]) for _ in range(max(1, args.repeat)))
    row["kernel G terms/s/core"] = f"{n_keys * n_queries * dim / cpu / 1e9:.1f}"
    if matchers:
        row["ivf recall@10"] = f"{recall_at_k(matchers['m:faiss_ivf'].search(queries, K)[1], keys, queries, K):.3f}"
        row["kernel_ivf recall@10"] = (
            f"{recall_at_k(matchers['m:kernel_ivf'].search(queries, K)[1], keys, queries, K):.3f}")
    return row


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
    print(f"memory-check: B={queries.shape[0]} N={keys.shape[0]} d=32 k={K} kernel matcher {seconds:.1f} s, "
          f"peak RSS {peak_rss_mb():.0f} MiB (after data {before:.0f} MiB); a dense B x N float32 matrix would be "
          f"{queries.shape[0] * keys.shape[0] * 4 / 2**30:.0f} GiB", flush=True)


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
        "real": {"keys": real[: max(sizes_n)], "queries": real[max(sizes_n):]},
    }
    zero = float((pools["real"]["keys"] == 0).all(dim=1).float().mean())
    print(f"real data: {zero:.0%} of the keys are all-zero situations", flush=True)
    rows = []
    for kind in args.data:
        for dim in args.dims:
            for n_keys in sizes_n:
                for n_queries in sizes_b:
                    row = run_cell(kind, dim, n_keys, n_queries, pools, args)
                    rows.append(row)
                    print(markdown_table([row]).splitlines()[-1], flush=True)
    print()
    print(f"k = {K}, milliseconds per search (median of {args.repeat} interleaved rounds), "
          f"{args.threads} threads; faiss/kernel = speed-up of the kernel over FAISS flat; {build_line()}")
    print(markdown_table(rows))
    if args.memory:
        print()
        result = subprocess.run([sys.executable, __file__, "--memory-only", "--threads", str(args.threads)],
                                capture_output=True, text=True)
        print(result.stdout.strip() or result.stderr[-2000:])
    save_json(args.json, {"machine": info, "rows": rows})


if __name__ == "__main__":
    main()
