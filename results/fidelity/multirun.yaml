hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: /tmp/fid_study
    subdir: ${hydra.job.override_dirname}
  launcher:
    _target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
    n_jobs: 2
    backend: null
    prefer: processes
    require: null
    verbose: 0
    timeout: null
    pre_dispatch: 2*n_jobs
    batch_size: auto
    temp_folder: null
    max_nbytes: null
    mmap_mode: r
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params:
      experiment.reading: base,arena_2,arena_3,arena_5,moving_targets,targets_10,rotation_quarter,K_5,K_20,k_1,k_10,w_quarter,w_4,encoding_distance_zero,team_arena_2,team_arena_5
  help:
    app_name: lazyq
    header: 'lazyq: lazy (memory-based) Q-learning for robot teams, Touzet''s CMOMMT
      experiments.

      `lazyq` runs the default job (random, center-of-gravity, A-CMOMMT side by side);

      `lazyq experiment=fig9` (fig2, fig3, fig4, fig6_8, fig10, fig11, beyond) reproduces
      a figure;

      `lazyq -m ... aggregator=min,mean,max` sweeps; `lazyq --config-dir DIR` adds
      your own configs.

      '
    footer: 'Docs: README.md and docs/ of lazyq_torch. Hydra''s own flags: lazyq --hydra-help

      '
    template: '${hydra.help.header}

      == Configuration groups ==

      Compose your configuration from those groups (group=option)


      $APP_CONFIG_GROUPS


      == Config ==

      Override anything in the config (foo.bar=value)


      $CONFIG


      ${hydra.help.footer}

      '
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks:
    fidelity_table:
      _target_: lazyq_torch.experiments.fidelity.GatherTable
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra/launcher=local
    - hydra.sweep.dir=/tmp/fid_study
    - hydra.mode=MULTIRUN
    task:
    - experiment=fidelity
  job:
    name: lazyq
    chdir: false
    override_dirname: experiment=fidelity
    id: ???
    num: ???
    config_name: config
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys:
        - hydra/launcher
        - hydra.launcher.n_jobs
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /tmp/fid_snap
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: lazyq_torch.conf
      schema: pkg
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: ???
    choices:
      experiment: fidelity
      memory@experiment.memories.team: team
      policy@experiment.policies.acmommt: acmommt
      policy@experiment.policies.center_of_gravity: center_of_gravity
      policy@experiment.policies.random: random
      memory: single_robot
      policy: lazy_q
      aggregator: min
      matcher: auto
      sim: default
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: local
      hydra/output: default
  verbose: false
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
  reading: base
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
