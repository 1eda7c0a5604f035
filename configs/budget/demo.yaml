# @package _global_
# A CPU demo that runs in minutes (use with model=1M): a smaller search, 3000 agent steps, 1000 seed steps.
# Learning curves from this budget are not comparable with the published ones.
steps: 3000
seed_steps: 1000
eval_every: 1500
eval_episodes: 2
checkpoint_every: 1000
agent:
  num_samples: 128
  num_elites: 16
  num_pi_trajs: 8
  iterations: 3
  batch_size: 64
