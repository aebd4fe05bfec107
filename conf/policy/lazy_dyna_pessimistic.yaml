# Beyond the paper (docs/beyond.md): the paper's Pessimistic Algorithm applied to a Dyna-style Q
# of the team count: Q(j) = count_j + discount * V(s'_j), reduced by the minimum over the similar
# set (a lower bound of the discounted number of targets the team will observe). In a team
# memory the count is shared by every robot ("distribution" problem); the minimum over k similar
# situations keeps the part of it that the robot's own situation explains (paper section 5).
_target_: lazyq_torch.policies.LazyQPolicy
n_candidates: 10
set_size: 5
action_weight: 1.0
situation_dim: null
utility: count
aggregator: min
discount: 0.9
n_sweeps: 30
