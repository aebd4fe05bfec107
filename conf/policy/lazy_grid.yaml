# Beyond the paper (docs/beyond.md): candidate actions from a fixed grid (9 rotations in
# [-1, 1] x 3 forwards in [0, 1], normalised) instead of the actions of the K nearest entries.
# A memory explored with held random actions (Fig. 9: 5% change) stores ~45 distinct actions in
# 900 entries, so the K nearest entries often propose one action K times.
_target_: lazyq_torch.policies.LazyQPolicy
n_candidates: 10
set_size: 5
action_weight: 1.0
situation_dim: null
candidates: grid
grid_rotations: 9
grid_forwards: 3
