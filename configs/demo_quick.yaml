# `python recipes/demo.py --config-name demo_quick`: the demo's every step at tiny sizes, seconds beyond the start
# (the tests run it). Its table and figure go to a fresh folder under outputs/quick/ (gitignored).
defaults:
  - demo
  - _self_

episodes: 3
held_out_episodes: 1
episode_length: 40
horizon_steps: 2
eval_episodes: 2
online_episodes: 1
planner_samples: 16
planner_iterations: 1
curve_episode_length: 20
min_transitions: 4
latent_steps: 3
latent_sphere_dim: 8

hydra:
  run:
    dir: outputs/quick/demo/${now:%Y-%m-%d_%H-%M-%S-%f}
