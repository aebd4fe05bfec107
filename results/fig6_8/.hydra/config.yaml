seed: 0
device: cpu
n_threads: 1
progress: false
tensorboard: false
derive_seed: true
sim:
  _target_: lazyq_torch.sim.CMOMMT
  n_envs: 1
  n_robots: 10
  n_targets: 15
  arena_radius: 5.0
  sensor_range: 1.0
  robot_max_speed: 0.1
  target_max_speed: 0.075
  p_turn: 0.05
  n_sectors: 16
  static_targets: false
  allow_fast_targets: false
matcher:
  _target_: lazyq_torch.matchers.CdistMatcher
  _partial_: true
  tie_break: random
aggregator:
  _target_: lazyq_torch.aggregators.Aggregator
  reduction: min
policy:
  _target_: lazyq_torch.policies.RandomPolicy
  p_change: 0.05
memory:
  path: null
  save: true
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
experiment:
  policies:
    center_of_gravity:
      _target_: lazyq_torch.policies.CenterOfGravityPolicy
      wander_p_change: 0.05
    acmommt:
      _target_: lazyq_torch.policies.ACMOMMTPolicy
      target_repel_until: 0.4
      target_full_from: 0.64
      robot_full_until: 1.0
      robot_zero_at: 1.6
      robot_weight: 1.0
      shared_target_weight: 0.1
      wander_p_change: 0.05
  name: fig6_8
  runner: lazyq_torch.experiments.fig6_8.run
  robots: ${range:1,31}
  radii:
  - 1
  - 2
  - 3
  - 4
  - 5
  - 6
  - 7
  - 8
  - 9
  n_runs: 5
  n_steps: 600
