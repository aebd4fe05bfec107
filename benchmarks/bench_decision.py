"""Lazy-Q decisions of B robots against a two-FAISS-search baseline, per matcher and per variant.

Memory: N = 600 (the Fig. 11 team memory: 5 robots re-drawing their action every step among 10
moving targets, radius 3) and N = 10,000 (the same exploration, longer); D = 32, K = 10
candidates, k = 5, min aggregator. Queries: situations of B robots of a fresh world of the same
kind (some robots sense nothing: exact ties).

Baseline: what one writes with FAISS: ``IndexFlat(32, L1).search(s, K)`` for the candidates,
then ``IndexFlat(34, L1).search([s, a_c], k)`` for the B x K similar sets, min over the
utilities, argmax (no tie-breaking at all). Ours: ``LazyQPolicy(memory, matcher=...).act(s)``
(one decision step, as the experiments' loop calls it), which also breaks every tie at random
as docs/design.md §4 requires. The path follows the matcher's capabilities: ``auto``,
``kernel`` and ``cdist`` delegate their exact L1 searches (the compiled decision where the
kernels build); with ``faiss_flat`` FAISS does every search (``k + 1`` wide, and again for the
rows tied at the k-th distance). "torch path": ``cdist`` with the compiled kernels off
(``LAZYQ_KERNELS=0``; timed up to ``--torch-max-batch``); "auto vs torch path": its time over
``auto``'s (the speed-up of the compiled decision).

Second table: every variant config of ``conf/policy/`` on its path (``act``), against the
paper's rule (``lazy_q``) in the same run.

Usage::

    python benchmarks/bench_decision.py [--threads 1] [--repeat 5] [--quick]
    python benchmarks/bench_decision.py --threads 1 --matchers faiss_flat --batches 1 30 --no-variants --no-torch-path
"""

from __future__ import annotations

import argparse
from pathlib import Path

import _common  # noqa: F401
import numpy as np
import torch

from _common import build_line, fmt_ms, interleaved, machine, markdown_table, print_machine, save_json


def team_memory(n_entries: int, seed: int = 1):
    from lazyq_torch.memory import explore
    from lazyq_torch.policies import RandomPolicy
    from lazyq_torch.sim import CMOMMT

    return explore(CMOMMT(1, 5, 10, arena_radius=3.0, seed=seed), RandomPolicy(1.0), -(-n_entries // 5)).truncate(
        n_entries
    )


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
        keys = np.concatenate(
            [np.repeat(queries, K, axis=0), self.action_weight * candidate_actions.reshape(-1, 2)], axis=1
        )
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


def variant(name: str, memory):
    """The policy of ``conf/policy/<name>.yaml`` over ``memory`` (cdist matcher, min aggregator)."""
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from lazyq_torch.app import CONFIG_DIR

    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"policy={name}", "matcher=cdist", "aggregator=min"])
    build = instantiate(cfg.policy, _partial_=True)
    return build(memory=memory, matcher=instantiate(cfg.matcher), aggregator=instantiate(cfg.aggregator), seed=0)


MATCHERS = ("auto", "kernel", "cdist", "faiss_flat")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="B up to 300")
    parser.add_argument("--torch-max-batch", type=int, default=300, help="time the torch path up to this B")
    parser.add_argument("--no-variants", action="store_true", help="skip the variants table")
    parser.add_argument(
        "--matchers", nargs="+", default=list(MATCHERS), choices=MATCHERS, help="the matchers timed (default: all)"
    )
    parser.add_argument(
        "--batches",
        nargs="+",
        type=int,
        default=None,
        help="the B timed (default: 30 300 10000, or 30 300 with --quick)",
    )
    parser.add_argument("--sizes", nargs="+", type=int, default=[600, 10_000], help="the memory sizes N")
    parser.add_argument("--no-torch-path", action="store_true", help="skip the torch path (LAZYQ_KERNELS=0)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    import faiss

    from lazyq_torch.app import CONFIG_DIR
    from lazyq_torch.policies import LazyQPolicy

    if args.threads:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()
    faiss.omp_set_num_threads(threads)
    info = machine()
    print_machine(info)
    batches = args.batches or ([30, 300] if args.quick else [30, 300, 10_000])
    matchers = tuple(args.matchers)
    all_queries = situations(max(batches))
    rows, variant_rows = [], []
    names = sorted(p.stem for p in (Path(CONFIG_DIR) / "policy").glob("lazy_*.yaml"))
    for n_entries in args.sizes:
        memory = team_memory(n_entries)
        policies = {
            name: LazyQPolicy(memory, matcher=name, n_candidates=10, set_size=5, aggregator="min") for name in matchers
        }
        torch_only = LazyQPolicy(memory, n_candidates=10, set_size=5, aggregator="min")
        baseline = TwoFaissSearches(memory, n_candidates=10, set_size=5)
        variants = {} if args.no_variants else {name: variant(name, memory) for name in names}
        for n_queries in batches:
            queries = all_queries[:n_queries].contiguous()
            queries_np = queries.numpy()
            candidates = {"baseline": lambda: baseline.decide(queries_np)}
            for name, policy in policies.items():
                candidates[name] = lambda policy=policy: policy.act(queries)
            if n_queries <= args.torch_max_batch and not args.no_torch_path:
                candidates["torch path"] = lambda: without_kernels(torch_only.act, queries)
            times = interleaved(candidates, repeat=args.repeat)
            zero = float((queries == 0).all(dim=1).float().mean())
            row = {
                "N": n_entries,
                "B": n_queries,
                "robots sensing nothing": f"{zero:.0%}",
                "baseline (ms)": fmt_ms(times["baseline"]),
            }
            for name in matchers:
                row[f"{name} (ms)"] = fmt_ms(times[name])
                row[f"{name} speed-up"] = f"{times['baseline'] / times[name]:.1f}x"
            row["torch path (ms)"] = fmt_ms(times.get("torch path"))
            row["auto vs torch path"] = (
                f"{times['torch path'] / times['auto']:.1f}x" if "torch path" in times and "auto" in times else "-"
            )
            row["paths"] = ", ".join(f"{name}: {policies[name].path}" for name in matchers)
            rows.append(row)
            print(markdown_table([row]).splitlines()[-1], flush=True)
            if variants and 30 <= n_queries <= 300:
                vtimes = interleaved(
                    {name: (lambda p=p: p.act(queries)) for name, p in variants.items()}, repeat=args.repeat
                )
                for name, policy in variants.items():
                    variant_rows.append(
                        {
                            "N": n_entries,
                            "B": n_queries,
                            "config": name,
                            "path": policy.path,
                            "act (ms)": fmt_ms(vtimes[name]),
                            "vs lazy_q": f"{vtimes[name] / vtimes['lazy_q']:.2f}x",
                        }
                    )
                print(markdown_table(variant_rows[-len(variants) :]), flush=True)
    print()
    print(
        f"D = 32, K = 10, k = 5, min aggregator; {threads} threads; act of B robots; "
        f"median of {args.repeat} interleaved rounds; {build_line()}"
    )
    print(markdown_table(rows))
    if variant_rows:
        print()
        print("Variants (conf/policy/lazy_*.yaml, cdist matcher), act time relative to lazy_q in the same run:")
        print(markdown_table(variant_rows))
    save_json(args.json, {"machine": info, "threads": threads, "rows": rows, "variants": variant_rows})


if __name__ == "__main__":
    main()
