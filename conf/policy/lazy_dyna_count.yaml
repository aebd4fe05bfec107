# Beyond the paper (docs/beyond.md): Dyna-style Q of the team count, Q(j) = count_j + discount *
# V(s'_j): the discounted number of targets observed from entry j on, which is the performance
# measure itself, with mean similar-set values (the expected value rather than a lower bound).
_target_: lazyq_torch.policies.LazyQPolicy
n_candidates: 10
set_size: 5
action_weight: 1.0
situation_dim: null
utility: count
aggregator: mean
discount: 0.9
n_sweeps: 30
