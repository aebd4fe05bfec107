"""Lazy-Q decisions of B robots: ``LazyQPolicy.decide`` against a two-FAISS-search baseline.

Memory: N = 600 (the Fig. 11 team memory: 5 robots re-drawing their action every step among 10
moving targets, radius 3) and N = 10,000 (the same exploration, longer); D = 32, K = 10
candidates, k = 5, min aggregator. Queries: situations of B robots of a fresh world of the same
kind (many robots sense nothing: exact ties).

Baseline: what one writes with FAISS: ``IndexFlat(32, L1).search(s, K)`` for the candidates,
then ``IndexFlat(34, L1).search([s, a_c], k)`` for the B x K similar sets, min over the
utilities, argmax (no tie-breaking at all). Ours: ``LazyQPolicy(memory).decide`` (cdist matcher,
fused path: the compiled kernel where it builds), which also breaks every tie at random as
DESIGN.md section 4 requires.

Also "ours, torch path": the same policy with the compiled kernels off (``LAZYQ_KERNELS=0``:
torch.cdist + topk, as before the kernels; timed up to ``--torch-max-batch``). Both run with the
same number of threads; ``--threads 1`` is the setting of simulation loops and parallel sweeps
(DESIGN §8).

Usage::

    python benchmarks/bench_decision.py [--threads 1] [--repeat 5]
"""

from __future__ import annotations

import argparse

import _common  # noqa: F401
import numpy as np
import torch

from _common import fmt_ms, interleaved, machine, markdown_table, print_machine, save_json


def team_memory(n_entries: int, seed: int = 1):
    from lazyq_torch.memory import explore
    from lazyq_torch.policies import RandomPolicy
    from lazyq_torch.sim import CMOMMT

    return explore(CMOMMT(1, 5, 10, arena_radius=3.0, seed=seed), RandomPolicy(1.0), -(-n_entries // 5)).truncate(
        n_entries)


def situations(n_robots_total: int, seed: int = 5) -> torch.Tensor:
    from lazyq_torch.sim import CMOMMT

    sim = CMOMMT(-(-n_robots_total // 10), 10, 15, arena_radius=3.0, seed=seed)
    return sim.reset().reshape(-1, 32)[:n_robots_total].contiguous()


class TwoFaissSearches:
    """The baseline decision: two FAISS flat L1 searches and the same aggregation."""

    def __init__(self, memory, n_candidates: int, set_size: int, action_weight: float = 1.0) -> None:
        import faiss

        self.actions = memory.actions.numpy()
        self.utilities = memory.utilities.numpy().astype(np.float32)
        self.situation_index = faiss.IndexFlat(memory.dim, faiss.METRIC_L1)
        self.situation_index.add(np.ascontiguousarray(memory.situations.numpy()))
        self.key_index = faiss.IndexFlat(memory.dim + 2, faiss.METRIC_L1)
        self.key_index.add(np.ascontiguousarray(memory.keys(action_weight).numpy()))
        self.n_candidates, self.set_size, self.action_weight = n_candidates, set_size, action_weight

    def decide(self, queries: np.ndarray) -> np.ndarray:
        n_queries, K = queries.shape[0], self.n_candidates
        _, candidates = self.situation_index.search(queries, K)
        candidate_actions = self.actions[candidates]  # (B, K, 2)
        keys = np.concatenate([np.repeat(queries, K, axis=0), self.action_weight * candidate_actions.reshape(-1, 2)],
                              axis=1)
        _, similar = self.key_index.search(np.ascontiguousarray(keys, dtype=np.float32), self.set_size)
        bounds = self.utilities[similar].reshape(n_queries, K, self.set_size).min(axis=2)
        return candidate_actions[np.arange(n_queries), bounds.argmax(axis=1)]


def without_kernels(function, *args):
    from lazyq_torch import native

    native.set_enabled(False)
    try:
        return function(*args)
    finally:
        native.set_enabled(True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="B up to 300")
    parser.add_argument("--torch-max-batch", type=int, default=300, help="time the torch path up to this B")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    import faiss

    from lazyq_torch.policies import LazyQPolicy

    if args.threads:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()
    faiss.omp_set_num_threads(threads)
    info = machine()
    print_machine(info)
    batches = [30, 300] if args.quick else [30, 300, 10_000]
    all_queries = situations(max(batches))
    rows = []
    for n_entries in (600, 10_000):
        memory = team_memory(n_entries)
        ours = LazyQPolicy(memory, n_candidates=10, set_size=5, aggregator="min")
        torch_only = LazyQPolicy(memory, n_candidates=10, set_size=5, aggregator="min")
        baseline = TwoFaissSearches(memory, n_candidates=10, set_size=5)
        for n_queries in batches:
            queries = all_queries[:n_queries].contiguous()
            queries_np = queries.numpy()
            candidates = {"baseline": lambda: baseline.decide(queries_np), "ours": lambda: ours.decide(queries)}
            if n_queries <= args.torch_max_batch:
                candidates["torch path"] = lambda: without_kernels(torch_only.decide, queries)
            times = interleaved(candidates, repeat=args.repeat)
            zero = float((queries == 0).all(dim=1).float().mean())
            row = {"N": n_entries, "B": n_queries, "robots sensing nothing": f"{zero:.0%}",
                   "baseline (ms)": fmt_ms(times["baseline"]), "ours (ms)": fmt_ms(times["ours"]),
                   "speed-up": f"{times['baseline'] / times['ours']:.1f}x",
                   "ours, torch path (ms)": fmt_ms(times.get("torch path")),
                   "ours per robot (us)": f"{times['ours'] / n_queries * 1e6:.1f}"}
            rows.append(row)
            print(markdown_table([row]).splitlines()[-1], flush=True)
    print()
    print(f"D = 32, K = 10, k = 5, min aggregator; {threads} threads; kernel path: {ours._kernel}; "
          f"median of {args.repeat} interleaved rounds")
    print(markdown_table(rows))
    save_json(args.json, {"machine": info, "threads": threads, "rows": rows})


if __name__ == "__main__":
    main()
