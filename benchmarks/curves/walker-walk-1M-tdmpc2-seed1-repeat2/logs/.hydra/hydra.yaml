hydra:
  run:
    dir: benchmarks/curves/walker-walk-1M-tdmpc2-seed1-repeat2/logs
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${task.name}/${agent.name}-${model.size}/${sweep_setting:${hydra.sweep.dir},${hydra.overrides.task},${oc.select:hydra.sweeper.params,null}}/seed${seed}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params: null
  help:
    app_name: ${hydra.job.name}
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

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
    - hydra.run.dir=benchmarks/curves/walker-walk-1M-tdmpc2-seed1-repeat2/logs
    - hydra.mode=RUN
    task:
    - task=walker-walk
    - agent=tdmpc2
    - model=1M
    - seed=1
    - steps=40000
    - eval_every=2000
    - eval_episodes=3
    - eval_at_start=false
    - num_threads=1
    - logger=csv
    - checkpoint_every=1000
    - run_dir=benchmarks/curves/walker-walk-1M-tdmpc2-seed1-repeat2
  job:
    name: train
    chdir: null
    override_dirname: agent=tdmpc2,checkpoint_every=1000,eval_at_start=false,eval_episodes=3,eval_every=2000,logger=csv,model=1M,num_threads=1,run_dir=benchmarks/curves/walker-walk-1M-tdmpc2-seed1-repeat2,seed=1,steps=40000,task=walker-walk
    id: ???
    num: ???
    config_name: train
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/main
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /tmp/bench1/recipes/../configs
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: /work/main/benchmarks/curves/walker-walk-1M-tdmpc2-seed1-repeat2/logs
    choices:
      budget: full
      logger: csv
      model: 1M
      agent: tdmpc2
      task: walker-walk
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
