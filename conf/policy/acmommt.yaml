# A-CMOMMT force vectors without communication (docs/design.md §6, §9); distances in sensor ranges.
_target_: lazyq_torch.policies.ACMOMMTPolicy
target_repel_until: 0.4
target_full_from: 0.64
robot_full_until: 1.0
robot_zero_at: 1.6
robot_weight: 1.0
shared_target_weight: 0.1
wander_p_change: 0.05
