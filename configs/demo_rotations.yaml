# `make demo` (issue 2): fit one rotation per fixed primitive action on walker-walk and compare its one-step
# prediction error on held-out transitions with two baselines. Typed by DemoConfig in recipes/demo_rotations.py.
defaults:
  - demo_rotations_schema
  - _self_

domain: walker
task: walk
frame_skip: 2            # TD-MPC2's action repeat on DMControl
num_primitives: 8        # k fixed random action vectors
episodes: 10             # 500 agent steps each
episode_steps: 500
held_out_episodes: 2     # the last episodes are the held-out set
sphere_map: stereographic
sphere_scale: null       # null: sqrt(d), so normalised observations land around |x / scale| ~ 1
seed: 0
plot: true
