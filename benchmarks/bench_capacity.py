"""A capacity-bounded memory: ``Matcher.replace`` of a few entries against rebuilding the index.

An episodic-control learner (MFEC, NEC) keeps N entries per action; once full, each write of n
new entries overwrites the n oldest. Timed per write, each followed by the search that comes
next (one query, k = 11, as MFEC's per-step estimate; it pays any deferred work, e.g. packing):

* ``replace``: ``matcher.replace(slots, new)`` then ``search``;
* ``rebuild``: ``matcher.reset()`` and ``matcher.add(keys)`` of the whole updated memory (what
  ``examples/mfec_cartpole.py`` did before), then ``search``.

Uniform keys, d = 32, n = 100 new entries per write, N = 1k, 10k, 100k; one thread; both
timed in turn in the same run (median of ``--repeat`` rounds); ratio = rebuild / replace.
Before timing, each matcher's replaced memory is checked to search exactly as the rebuilt one.

Usage::

    python benchmarks/bench_capacity.py [--repeat 5] [--sizes 1000 10000 100000]
"""

from __future__ import annotations

import argparse

import _common  # noqa: F401
import torch

from _common import fmt_ms, interleaved, machine, markdown_table, print_machine


def measure(name: str, keys: torch.Tensor, query: torch.Tensor, args: argparse.Namespace) -> dict[str, float]:
    """Median seconds of a write + search by replace and by rebuild, for one matcher and one N."""
    from lazyq_torch.matchers import make_matcher

    n_keys = keys.shape[0]
    replaced, rebuilt = make_matcher(name, n_threads=1), make_matcher(name, n_threads=1)
    replaced.add(keys)
    rebuilt.add(keys)
    memory = {"replace": keys.clone(), "rebuild": keys.clone()}  # the learner's own copies
    writes = {"replace": 0, "rebuild": 0}
    streams = {"replace": torch.Generator().manual_seed(1), "rebuild": torch.Generator().manual_seed(1)}

    def write(which: str) -> tuple[torch.Tensor, torch.Tensor]:
        """The next n oldest slots and n new keys (fresh ones: no duplicates, so no ties)."""
        count = writes[which]
        writes[which] += 1
        slots = (count * args.n_new + torch.arange(args.n_new)) % n_keys
        chunk = torch.rand(args.n_new, args.dim, generator=streams[which])
        memory[which][slots] = chunk
        return slots, chunk

    def by_replace() -> None:
        slots, chunk = write("replace")
        replaced.replace(slots, chunk)
        replaced.search(query, args.k)

    def by_rebuild() -> None:
        write("rebuild")
        rebuilt.reset()
        rebuilt.add(memory["rebuild"])
        rebuilt.search(query, args.k)

    by_replace()
    by_rebuild()
    probe = torch.cat([query, memory["replace"][:5]])
    for k in (1, args.k):
        for a, b in zip(
            replaced.search(probe, k, generator=torch.Generator()),
            rebuilt.search(probe, k, generator=torch.Generator()),
            strict=True,
        ):
            if not torch.equal(a, b):
                raise SystemExit(f"{name}, N={n_keys}: the replaced memory searches unlike the rebuilt one")
    return interleaved({"replace": by_replace, "rebuild": by_rebuild}, args.repeat)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    parser.add_argument("--n-new", type=int, default=100)
    parser.add_argument("--dim", type=int, default=32)
    parser.add_argument("--k", type=int, default=11)
    parser.add_argument("--matchers", nargs="+", default=["auto", "kernel", "cdist", "faiss_flat"])
    args = parser.parse_args()

    import faiss

    torch.set_num_threads(1)
    faiss.omp_set_num_threads(1)
    print_machine(machine())
    generator = torch.Generator().manual_seed(0)
    rows = []
    for n_keys in args.sizes:
        keys = torch.rand(n_keys, args.dim, generator=generator)
        query = torch.rand(1, args.dim, generator=generator)
        for name in args.matchers:
            times = measure(name, keys, query, args)
            rows.append(
                {
                    "matcher": name,
                    "N": n_keys,
                    "n new": args.n_new,
                    "replace + search (ms)": fmt_ms(times["replace"]),
                    "rebuild + search (ms)": fmt_ms(times["rebuild"]),
                    "ratio (rebuild / replace)": f"{times['rebuild'] / times['replace']:.1f}x",
                }
            )
            print(rows[-1], flush=True)
    print()
    print(f"d = {args.dim}, k = {args.k}, one query per search, one thread, median of {args.repeat} rounds")
    print(markdown_table(rows))


if __name__ == "__main__":
    main()
