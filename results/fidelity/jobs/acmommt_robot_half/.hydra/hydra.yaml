hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: /tmp/fid_study2
    subdir: ${experiment.reading}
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
      experiment.reading: base,arena_2,arena_3,arena_5,moving_targets,targets_10,rotation_quarter,K_5,K_20,k_1,k_10,w_quarter,w_4,encoding_distance_zero,team_arena_2,team_arena_5,speed_25,speed_50,speed_100,cog_full_speed,cog_wander_redraw,acmommt_robot_half,acmommt_robot_double,acmommt_shared_half,acmommt_shared_double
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
    - hydra.sweep.dir=/tmp/fid_study2
    - hydra.sweep.subdir=${experiment.reading}
    - hydra.mode=MULTIRUN
    task:
    - experiment.reading=acmommt_robot_half
    - experiment=fidelity
  job:
    name: lazyq
    chdir: false
    override_dirname: experiment.reading=acmommt_robot_half,experiment=fidelity
    id: lazyq_5
    num: 5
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
    output_dir: /tmp/fid_study2/acmommt_robot_half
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
