seed: 0
device: cpu
n_threads: 1
progress: auto
tensorboard: true
derive_seed: true
sim:
  _target_: lazyq_torch.sim.CMOMMT
  n_envs: 1
  n_robots: 10
  n_targets: 10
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
  name: fig4
  runner: lazyq_torch.experiments.fig3_4.run_fig4
  memory_sizes:
  - 10000
  - 20000
  - 40000
  set_sizes: ${range:1,11}
  action_weight: 1.0
