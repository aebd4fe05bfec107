# Beyond the paper (docs/beyond.md): the utility of an entry is the team count after its step
# (the paper's stored M, the objective itself) instead of the sign of its change, averaged over
# the similar set (a count has a meaningful mean; its minimum is mostly "how few targets were
# around"). Everything else is the paper's rule.
_target_: lazyq_torch.policies.LazyQPolicy
n_candidates: 10
set_size: 5
action_weight: 1.0
situation_dim: null
utility: count
aggregator: mean
