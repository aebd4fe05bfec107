# Exact L1 k-nearest-neighbours with torch (any device). A factory (_partial_): the lazy
# policy builds one matcher for situations and one for keys [s, w a].
_target_: lazyq_torch.matchers.CdistMatcher
_partial_: true
tie_break: random
