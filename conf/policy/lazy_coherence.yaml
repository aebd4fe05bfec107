# Beyond the paper (docs/beyond.md): the set size k is chosen per memory by the section 4
# coherence analysis (lazyq_torch.coherence): the k in coherence_set_sizes where the memory's
# negative sets fall furthest below an incoherent memory's, i.e. where a similar set tells most
# about the action (set_size is the fallback for an empty memory).
_target_: lazyq_torch.policies.LazyQPolicy
n_candidates: 10
set_size: 5
action_weight: 1.0
situation_dim: null
set_size_rule: coherence
coherence_set_sizes: [2, 3, 4, 5, 6, 7, 8, 9, 10]
