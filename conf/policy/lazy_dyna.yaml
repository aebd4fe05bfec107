# Beyond the paper (docs/beyond.md): Dyna-style Q over the memory's own transitions (paper
# section 5: "an exact Q could be used"). Q(j) = u_j + discount * V(s'_j), V = the decision
# rule's best bound at the next situation, iterated n_sweeps times; the sign utility and the
# job's aggregator (min: a pessimistic Q) as in the paper. discount 0.9 looks ~10 steps ahead,
# about one sensor range of travel.
_target_: lazyq_torch.policies.LazyQPolicy
n_candidates: 10
set_size: 5
action_weight: 1.0
situation_dim: null
utility: sign
discount: 0.9
n_sweeps: 30
