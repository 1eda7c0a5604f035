# @package _global_
# Seconds per run, for tests: tiny networks, a tiny search, 25-step episodes, one eval episode. No training
# metrics by default (the logger group's default becomes `none`); an explicit `logger=...` still wins.
defaults:
  - override /logger: none
  - _self_

steps: 60
seed_steps: 30
eval_every: 60
eval_episodes: 1
checkpoint_every: 20
task:
  episode_length: 25
model:
  size: tiny
  latent_dim: 16
  enc_dim: 16
  mlp_dim: 16
  num_q: 2
  num_bins: 11
agent:
  num_samples: 16
  num_elites: 4
  num_pi_trajs: 2
  iterations: 1
  batch_size: 8
num_threads: 1
