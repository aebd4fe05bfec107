"""Small searches: ``Matcher.search`` of a few queries against a raw FAISS flat L1 search.

Per-step searches of one robot or a few (the PettingZoo env, a single-robot learner, an
episodic-control agent) are this size: the checks, the tie seeds and the tie-breaking must not
cost more than the search. N = 600 keys (uniform, d = 32), k = 10, one thread; each matcher
with random tie-breaking on, timed in turn with ``faiss.IndexFlat(32, METRIC_L1).search`` of
the same queries (no ties broken) in the same run. Target: within 1.2x of FAISS at
B = 10 and 2x at B = 1 (ratio = ours / FAISS).

Usage::

    python benchmarks/bench_small_calls.py [--repeat 7] [--n-keys 600]
"""

from __future__ import annotations

import argparse

import _common  # noqa: F401
import torch

from _common import interleaved, machine, markdown_table, print_machine


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--n-keys", type=int, default=600)
    parser.add_argument("--dim", type=int, default=32)
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--matchers", nargs="+", default=["auto", "kernel", "cdist", "faiss_flat"])
    args = parser.parse_args()

    import faiss

    from lazyq_torch.matchers import make_matcher

    torch.set_num_threads(1)
    faiss.omp_set_num_threads(1)
    info = machine()
    print_machine(info)
    g = torch.Generator().manual_seed(0)
    keys = torch.rand(args.n_keys, args.dim, generator=g)
    index = faiss.IndexFlat(args.dim, faiss.METRIC_L1)
    index.add(keys.numpy())
    matchers = {}
    for name in args.matchers:
        matchers[name] = make_matcher(name)
        matchers[name].add(keys)
    rows = []
    for batch in (1, 10, 100):
        queries = torch.rand(batch, args.dim, generator=g)
        array = queries.numpy()
        candidates = {"faiss": lambda: index.search(array, args.k)}
        for name, matcher in matchers.items():
            candidates[name] = lambda m=matcher: m.search(queries, args.k)
        times = interleaved(candidates, args.repeat)
        for name in matchers:
            rows.append(
                {
                    "B": batch,
                    "matcher": name,
                    "search (us)": f"{times[name] * 1e6:.1f}",
                    "raw FAISS (us)": f"{times['faiss'] * 1e6:.1f}",
                    "ours / FAISS": f"{times[name] / times['faiss']:.2f}x",
                }
            )
    print(
        f"\nN = {args.n_keys}, d = {args.dim}, k = {args.k}, one thread, random tie-breaking; median of "
        f"{args.repeat} interleaved rounds\n"
    )
    print(markdown_table(rows))


if __name__ == "__main__":
    main()
