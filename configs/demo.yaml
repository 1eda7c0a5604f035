# `make demo` (issue 6): SILEO on walker-walk at a CPU budget of minutes. Trains TD-MPC2 and SILEO with the same
# budget and seed (the SILEO run pre-trains with TD-MPC2 for agent.skills.pretrain_steps, prunes, then plans with
# skills), evaluates random actions, prints a summary table and writes the learning-curve and skill-graph PNGs.
# Typed by DemoConfig in recipes/demo.py; each run is composed from configs/train.yaml with `common` + its own
# overrides, so any train option can be set here. At this budget (600 agent steps, 250-step episodes, a
# smaller search) neither agent is near convergence: the demo shows the pipeline, not the paper's figures.
defaults:
  - demo_schema
  - _self_

task: walker-walk
seed: 1
random_episodes: 5
common:
  - model=1M
  - logger=csv
  - progress=true
  - steps=600
  - seed_steps=200
  - eval_every=300
  - eval_at_start=false
  - eval_episodes=2
  - checkpoint_every=0
  - num_threads=1          # one core for torch: the env steps in the other
  - task.episode_length=250
  - agent.num_samples=64
  - agent.num_elites=8
  - agent.num_pi_trajs=4
  - agent.iterations=2
  - agent.batch_size=32
runs:
  tdmpc2: [agent=tdmpc2]
  sileo: [agent=sileo, agent.skills.pretrain_steps=400, agent.skills.prune_every=100,
          agent.skills.prune_buffer_size=600, agent.skills.max_skills=64]
