# Exact L1 k-nearest-neighbours by the compiled CPU kernel (lazyq_torch.matchers.KernelMatcher;
# torch.cdist where it does not build). A lazy policy with it (or cdist, or auto) computes both
# searches of a decision in one compiled call.
_target_: lazyq_torch.matchers.KernelMatcher
_partial_: true
tie_break: random
