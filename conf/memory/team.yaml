# Lazy memory of the paper's Fig. 11 (cooperative learner): 120 steps of 5 robots among 10
# moving targets, robots re-drawing their action every step: 600 entries with the team reward
# as every robot's utility. The exploration arena is not given by the paper (choice: radius 3).
path: null
save: true
n_steps: 120
n_targets_min: 10
n_targets_max: 10
policy:
  _target_: lazyq_torch.policies.RandomPolicy
  p_change: 1.0
sim:
  n_envs: 1
  n_robots: 5
  arena_radius: 3.0
  static_targets: false
