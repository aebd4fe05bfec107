hydra:
  run:
    dir: /tmp/plain_fig68
  sweep:
    dir: multirun/${experiment.name}
    subdir: ${hydra.job.override_dirname}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params: null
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
  mode: RUN
  searchpath: []
  callbacks: {}
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra.run.dir=/tmp/plain_fig68
    - hydra.mode=RUN
    task:
    - experiment=fig6_8
    - tensorboard=false
    - progress=false
  job:
    name: lazyq
    chdir: false
    override_dirname: experiment=fig6_8,progress=false,tensorboard=false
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
    cwd: /tmp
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
    output_dir: /tmp/plain_fig68
    choices:
      experiment: fig6_8
      policy@experiment.policies.acmommt: acmommt
      policy@experiment.policies.center_of_gravity: center_of_gravity
      memory: single_robot
      policy: random
      aggregator: min
      matcher: cdist
      sim: default
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: basic
      hydra/output: default
  verbose: false
