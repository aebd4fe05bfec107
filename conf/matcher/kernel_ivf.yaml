# Approximate L1 search: an inverted file whose lists are scanned by the compiled L1 kernel
# (CPU; torch where it does not build); nprobe = nlist is exact. nlist 2048, nprobe 48:
# recall@10 0.973 on the 200,000-entry Fig. 4 memory; small memories train fewer lists.
_target_: lazyq_torch.matchers.KernelIVFMatcher
_partial_: true
tie_break: random
nlist: 2048
nprobe: 48
