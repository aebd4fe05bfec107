# Beyond the paper (docs/beyond.md): the paper's rule (sign utility, the job's aggregator) with
# situations compared after a circular Gaussian blur of each sensor ring (sigma 2 sectors,
# lazyq_torch.lazy.transforms.smooth_rings). Raw L1 treats neighbouring sectors as
# unrelated; blurred rings make a target seen at nearby bearings a near situation.
_target_: lazyq_torch.policies.LazyQPolicy
n_candidates: 10
set_size: 5
action_weight: 1.0
situation_dim: null
ring_smoothing: 2.0
