# The paper's "user-defined non-cooperative" policy: go to the centroid of the sensed targets.
_target_: lazyq_torch.policies.CenterOfGravityPolicy
wander_p_change: 0.05
