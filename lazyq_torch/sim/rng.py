"""Counter-based random numbers of the simulator (:mod:`lazyq_torch.hashing`).

A shared ``torch.Generator`` cannot make a batched simulator batch-independent: its draws
shift when the number of environments changes. Here every random number is a hash of
``(seed, stream, episode, step, environment, agent, draw)``, so environment ``e`` sees the
same numbers whether it runs alone or among thousands, on any device, with no Python loop.

The hash and its compiled kernel live at the package's ground floor
(:func:`lazyq_torch.hashing.counter_hash`), shared with the matchers' tie-breaking; this module
re-exports them for the simulator, with the stream of each use.
"""

from lazyq_torch.hashing import Counter, counter_hash, counter_prefix, counter_uniform, mix32

# Random streams of the counter-based generator: one per use, so that adding a draw for one
# quantity never shifts the draws of another.
STREAM_ROBOT_RADIUS, STREAM_ROBOT_ANGLE, STREAM_ROBOT_HEADING = 1, 2, 3
STREAM_TARGET_RADIUS, STREAM_TARGET_ANGLE, STREAM_TARGET_HEADING = 4, 5, 6
STREAM_TARGET_SPEED, STREAM_TARGET_TURN, STREAM_TARGET_NEW_HEADING = 7, 8, 9
STREAM_POLICY_BASE = 1000  # policies draw from streams >= this (see CMOMMT.agent_uniform)

__all__ = ["Counter", "STREAM_POLICY_BASE", "counter_hash", "counter_prefix", "counter_uniform", "mix32"]
