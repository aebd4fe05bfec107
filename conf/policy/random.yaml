# Held random action, re-drawn with probability p_change per step (docs/design.md §3).
_target_: lazyq_torch.policies.RandomPolicy
p_change: 0.05
