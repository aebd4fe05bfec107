# Approximate L1 search with a FAISS inverted file (the paper's "clustering method to
# pre-select the situations"); nprobe = nlist is exact.
_target_: lazyq_torch.matchers.FaissIVFMatcher
_partial_: true
tie_break: random
nlist: 64
nprobe: 16
