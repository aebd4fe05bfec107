# Beyond the paper (docs/beyond.md): candidates with equal lower bounds are ordered by the mean
# utility of their similar set, then by nearness (the paper: nearness only). With sign
# utilities the bound takes 3 values, so most decisions are ties among the K candidates.
_target_: lazyq_torch.policies.LazyQPolicy
n_candidates: 10
set_size: 5
action_weight: 1.0
situation_dim: null
order: mean
