# Root config of recipes/train.py. Defaults live in torchrl_sileo/config.py (typed, one comment per field
# saying where in the official TD-MPC2 code it comes from); the groups below only select and override.
defaults:
  - train_schema
  - task: walker-walk
  - agent: tdmpc2
  - model: 5M          # the published DMControl curves are of the 5M model
  - logger: wandb
  - budget: full       # full | demo (CPU minutes) | tiny (tests, seconds)
  - override hydra/launcher: local
  - _self_

hydra:
  run:
    dir: outputs/${task.name}/${agent.name}-${model.size}/seed${seed}
  # A sweep's runs: <task>/<agent>-<size>/<setting>/seed<seed>, where <setting> is key=value of the swept knobs
  # (torchrl_sileo/config.py::sweep_setting_dirname), so settings never share a folder; with only seeds swept:
  # <task>/<agent>-<size>/seed<seed>.
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${task.name}/${agent.name}-${model.size}/${sweep_setting:${hydra.sweep.dir},${hydra.overrides.task},${oc.select:hydra.sweeper.params,null}}/seed${seed}
