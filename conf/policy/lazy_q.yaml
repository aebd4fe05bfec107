# Lazy Q-learning (docs/design.md §4): K candidates by situation, similar sets of size k in
# the key space [s, w a], reduced by the `aggregator` group (min = the Pessimistic Algorithm).
# The matcher comes from the `matcher` group, the memory from the `memory` node.
_target_: lazyq_torch.policies.LazyQPolicy
n_candidates: 10
set_size: 5
action_weight: 1.0
situation_dim: null
