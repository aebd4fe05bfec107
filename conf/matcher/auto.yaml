# The fastest exact backend for the sizes and the device at hand.
_target_: lazyq_torch.matchers.make_matcher
_partial_: true
name: auto
tie_break: random
