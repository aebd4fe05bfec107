"""Counter-based random numbers of the simulator (:mod:`lazyq_torch.hashing`).

A shared ``torch.Generator`` cannot make a batched simulator batch-independent: its draws
shift when the number of environments changes. Here every random number is a hash of
``(seed, stream, episode, step, environment, agent, draw)``, so environment ``e`` sees the
same numbers whether it runs alone or among thousands, on any device, with no Python loop.

The hash and its compiled kernel live at the package's ground floor
(:func:`lazyq_torch.hashing.counter_hash`), shared with the matchers' tie-breaking; this module
re-exports them for the simulator.
"""

from lazyq_torch.hashing import Counter, counter_hash, counter_prefix, counter_uniform, mix32

__all__ = ["Counter", "counter_hash", "counter_prefix", "counter_uniform", "mix32"]
