# Beyond the paper (docs/beyond.md): lazy_count (team count after the step, mean over the
# similar set) on blurred sensor rings (sigma 2 sectors, as lazy_smooth). The best variant of
# the probes on the Fig. 9 setting.
_target_: lazyq_torch.policies.LazyQPolicy
n_candidates: 10
set_size: 5
action_weight: 1.0
situation_dim: null
utility: count
aggregator: mean
ring_smoothing: 2.0
