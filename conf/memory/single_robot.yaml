# Lazy memory of the paper's Fig. 9: one robot, random policy with 5% change probability,
# static targets (15..25 in the paper; n_targets is drawn uniformly in [n_targets_min,
# n_targets_max] per memory). The paper does not give the exploration arena; radius 1.5 makes
# the memory informative (p+/p0/p- close to the paper's 0.21/0.58/0.21; docs/design.md §3.3).
path: null          # load this safetensors file instead of exploring
save: true          # save an explored memory as <job dir>/memory*.safetensors
n_steps: 900
n_targets_min: 15
n_targets_max: 25
policy:
  _target_: lazyq_torch.policies.RandomPolicy
  p_change: 0.05
sim:
  n_envs: 1
  n_robots: 1
  arena_radius: 1.5
  static_targets: true
