seed: 0
device: cpu
n_threads: 1
progress: false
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
  baselines:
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
  variants:
    lazy_q:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 5
      action_weight: 1.0
      situation_dim: null
    lazy_count:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 5
      action_weight: 1.0
      situation_dim: null
      utility: count
      aggregation: mean
    lazy_dyna:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 5
      action_weight: 1.0
      situation_dim: null
      utility: sign
      discount: 0.9
      n_sweeps: 30
    lazy_dyna_count:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 5
      action_weight: 1.0
      situation_dim: null
      utility: count
      aggregation: mean
      discount: 0.9
      n_sweeps: 30
    lazy_dyna_pessimistic:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 5
      action_weight: 1.0
      situation_dim: null
      utility: count
      aggregation: min
      discount: 0.9
      n_sweeps: 30
    lazy_advantage:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 5
      action_weight: 1.0
      situation_dim: null
      utility: count
      aggregation: mean
      discount: 0.9
      n_sweeps: 30
      baseline: situation
      baseline_size: 10
    lazy_grid:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 5
      action_weight: 1.0
      situation_dim: null
      candidates: grid
      grid_rotations: 9
      grid_forwards: 3
    lazy_tiebreak:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 5
      action_weight: 1.0
      situation_dim: null
      secondary: mean
    lazy_coherence:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 5
      action_weight: 1.0
      situation_dim: null
      set_size_rule: coherence
      coherence_set_sizes:
      - 2
      - 3
      - 4
      - 5
      - 6
      - 7
      - 8
      - 9
      - 10
    lazy_smooth:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 5
      action_weight: 1.0
      situation_dim: null
      ring_smoothing: 2.0
    lazy_smooth_count:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 5
      action_weight: 1.0
      situation_dim: null
      utility: count
      aggregation: mean
      ring_smoothing: 2.0
    lazy_learned:
      _target_: lazyq_torch.policies.LazyQPolicy
      n_candidates: 10
      set_size: 5
      action_weight: 1.0
      situation_dim: null
      situation_transform:
        _target_: lazyq_torch.lazy.learned.LearnedEmbedding
        embedding: linear
        objective: utility
        embedding_dim: null
        hidden_dim: 64
        train_steps: 200
        learning_rate: 0.01
        weight_decay: 0.0
        batch_size: 128
        max_train_entries: 4000
        discount: 0.5
        scale: input
        seed: 0
  fig11:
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
    robots:
    - 1
    - 5
    - 10
    - 20
    - 30
    radii:
    - 1
    - 3
    - 5
    - 7
    - 9
    n_runs: 5
    n_steps: 600
    n_targets: 15
    collective:
      default:
        situation_dim: 16
      lazy_q:
        situation_dim: 16
        set_size: 1
  name: beyond
  runner: lazyq_torch.experiments.beyond.run
  parts:
  - fig9
  - fig11
  fig9:
    n_robots: 10
    n_targets: 10
    arena_radius: 5.0
    memory_size: 900
    n_runs: 30
    n_runs_baselines: 100
    n_steps: 1000
