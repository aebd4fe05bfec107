seed: 0
device: cpu
n_threads: 1
progress: auto
tensorboard: true
derive_seed: false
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
  _target_: lazyq_torch.matchers.make_matcher
  _partial_: true
  name: auto
  tie_break: random
aggregator:
  _target_: lazyq_torch.aggregators.Aggregator
  reduction: min
policy:
  _target_: lazyq_torch.policies.LazyQPolicy
  n_candidates: 10
  set_size: 5
  action_weight: 1.0
  situation_dim: null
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
    random:
      _target_: lazyq_torch.policies.RandomPolicy
      p_change: 0.05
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
  memories:
    team:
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
  name: fidelity
  runner: lazyq_torch.experiments.fidelity.run
  reading: acmommt_robot_double
  parts:
  - fig9
  - fig3
  - fig4
  - fig11
  skip_unaffected: true
  n_bootstrap: 2000
  choices:
    explore_arena_radius: 1.5
    explore_static_targets: true
    n_targets_min: 15
    n_targets_max: 25
    max_rotation: 1.0
    n_candidates: 10
    set_size: 5
    action_weight: 1.0
    sensor_encoding: proximity
    team_arena_radius: 3.0
    target_speed_ratio: 0.75
    cog_approach: centroid
    cog_wander_p_change: 0.05
    acmommt_robot_weight: 1.0
    acmommt_shared_target_weight: 0.1
  readings:
    base: {}
    arena_2:
      explore_arena_radius: 2.0
    arena_3:
      explore_arena_radius: 3.0
    arena_5:
      explore_arena_radius: 5.0
    moving_targets:
      explore_static_targets: false
    targets_10:
      n_targets_min: 10
      n_targets_max: 10
    rotation_quarter:
      max_rotation: 0.25
    K_5:
      n_candidates: 5
    K_20:
      n_candidates: 20
    k_1:
      set_size: 1
    k_10:
      set_size: 10
    w_quarter:
      action_weight: 0.25
    w_4:
      action_weight: 4.0
    encoding_distance_zero:
      sensor_encoding: distance_zero
    encoding_distance:
      sensor_encoding: distance
    team_arena_2:
      team_arena_radius: 2.0
    team_arena_5:
      team_arena_radius: 5.0
    speed_25:
      target_speed_ratio: 0.25
    speed_50:
      target_speed_ratio: 0.5
    speed_100:
      target_speed_ratio: 1.0
    cog_full_speed:
      cog_approach: full_speed
    cog_wander_redraw:
      cog_wander_p_change: 1.0
    acmommt_robot_half:
      acmommt_robot_weight: 0.5
    acmommt_robot_double:
      acmommt_robot_weight: 2.0
    acmommt_shared_half:
      acmommt_shared_target_weight: 0.05
    acmommt_shared_double:
      acmommt_shared_target_weight: 0.2
  fig9:
    n_robots: 10
    n_targets: 10
    arena_radius: 5.0
    n_steps: 1000
    n_runs: 20
    memory_sizes:
    - 100
    - 900
  fig3:
    memory_size: 10000
    n_memories: 4
    set_sizes: ${range:1,11}
    positive_set_size: 2
  fig4:
    readings:
    - base
    memory_sizes:
    - 10000
    - 25000
    - 50000
    - 100000
    - 200000
    n_replicates: 2
    set_size: 10
  fig11:
    robots:
    - 2
    - 5
    - 10
    - 20
    radii:
    - 2
    - 4
    - 6
    n_runs: 8
    n_steps: 600
    n_targets: 15
    memories:
      collective:
        n_steps: 600
        sim:
          n_robots: 1
