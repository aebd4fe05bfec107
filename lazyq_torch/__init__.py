"""lazyq_torch: a PyTorch tensor engine for lazy (memory-based) Q-learning in robot teams.

Reproduces Touzet, "Distributed Lazy Q-learning for Cooperative Mobile Robots": a batched
CMOMMT simulator, a lazy memory, pluggable L1 matchers, the Pessimistic Algorithm
(`Aggregator("min")`), baseline and lazy-Q policies, and the memory-coherence analysis.
"""

__version__ = "0.1.0"
