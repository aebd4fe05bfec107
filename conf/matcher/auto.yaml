# The fastest exact backend for the device at hand: the compiled kernel on CPU where it builds
# (else FAISS flat), torch cdist on accelerators.
_target_: lazyq_torch.matchers.make_matcher
_partial_: true
name: auto
tie_break: random
