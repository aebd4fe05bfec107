# Exact L1 k-nearest-neighbours with FAISS IndexFlat(METRIC_L1), on CPU.
_target_: lazyq_torch.matchers.FaissFlatMatcher
_partial_: true
tie_break: random
