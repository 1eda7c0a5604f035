# `make demo`: what SILEO does on walker-walk in a few CPU minutes (recipes/demo.py, typed by its DemoConfig):
# rotations against "no change" and an affine map on held-out transitions, a planner using them against random
# skills, and the planner learning online. Every setting can be overridden on the command line.
defaults:
  - demo_schema
  - _self_

task: walker-walk
seed: 0
num_primitives: 8
episodes: 10
held_out_episodes: 2
episode_length: 250
horizon_steps: 5
eval_episodes: 4
online_episodes: 4
planner_samples: 64
planner_iterations: 3
num_threads: 1
curve: benchmarks/fidelity/walker-walk-1M-seed1
curve_episode_length: 500
min_transitions: null
latent_steps: 400
latent_sphere_dim: 64
