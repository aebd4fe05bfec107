# Beyond the paper (docs/beyond.md): lazy_dyna_count minus a situation baseline: each entry's
# Q minus the mean Q of its baseline_size nearest entries by situation alone (an advantage
# Q(s, a) - V(s)). A count-like value mostly says how many targets were around an entry; the
# advantage keeps what its action added.
_target_: lazyq_torch.policies.LazyQPolicy
n_candidates: 10
set_size: 5
action_weight: 1.0
situation_dim: null
utility: count
aggregator: mean
discount: 0.9
n_sweeps: 30
baseline: situation
baseline_size: 10
