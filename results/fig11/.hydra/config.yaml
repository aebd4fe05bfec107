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
  memories:
    cooperative:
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
    collective:
      path: null
      save: true
      n_steps: 600
      n_targets_min: 10
      n_targets_max: 10
      policy:
        _target_: lazyq_torch.policies.RandomPolicy
        p_change: 1.0
      sim:
        n_envs: 1
        n_robots: 1
        arena_radius: 3.0
        static_targets: false
  policies:
    cooperative:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 5
      action_weight: 1.0
      situation_dim: null
    collective:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 1
      action_weight: 1.0
      situation_dim: 16
  name: fig11
  runner: lazyq_torch.experiments.fig11.run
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
