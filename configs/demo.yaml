# `make demo` (issue 6): SILEO on walker-walk at a CPU-small budget. Trains TD-MPC2 and SILEO with the same
# budget and seed (the SILEO run pre-trains with TD-MPC2 for agent.skills.pretrain_steps, prunes, then plans with
# skills), evaluates random actions, prints a summary table and writes the learning-curve and skill-graph PNGs.
# Typed by DemoConfig in recipes/demo.py; each run is composed from configs/train.yaml with `common` + its own
# overrides, so any train option can be set here.
defaults:
  - demo_schema
  - _self_

task: walker-walk
seed: 1
random_episodes: 5
common:
  - model=1M
  - budget=demo
  - logger=csv
  - steps=2000
  - seed_steps=500
  - eval_every=500
  - checkpoint_every=0
  - num_threads=1          # one core for torch: the env steps in the other
runs:
  tdmpc2: [agent=tdmpc2]
  sileo: [agent=sileo, agent.skills.pretrain_steps=1000, agent.skills.prune_every=500,
          agent.skills.prune_buffer_size=2000, agent.skills.max_skills=64]
