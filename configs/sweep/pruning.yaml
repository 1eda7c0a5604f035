# @package _global_
# Seeds x the paper's three pruning knobs (section 3.2: pruning frequency, accepted deviation, size of the buffer
# considered) for the SILEO agent, around the defaults of torchrl_sileo/config.py::SkillsConfig:
#   python recipes/train.py -m +sweep=pruning                                  # here, one run after another
#   python recipes/train.py -m +sweep=pruning hydra/launcher=joblib            # here, 2 runs at a time
#   python recipes/train.py -m +sweep=pruning hydra/launcher=submitit_slurm    # a SLURM job array
# 27 settings x 3 seeds = 81 runs. A command-line value replaces a knob's list (`seed=1`, `agent.skills.deviation=
# 1.5,3.0`); every run logs to the wandb group `pruning-<time>` (the sweep dir's name, or logger.group).
# Summarise with `python recipes/plot.py sweep multirun/pruning-<time>`.
defaults:
  - override /agent: sileo

hydra:
  sweep:
    dir: multirun/pruning-${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      seed: 1,2,3
      agent.skills.prune_every: 25000,50000,100000          # agent steps between prunings
      agent.skills.deviation: 1.5,2.0,3.0                   # overuse: occurrences > mean + deviation x std
      agent.skills.prune_buffer_size: 25000,50000,100000    # recent transitions the pruning considers
