# `python recipes/transfer.py --config-name transfer_quick`: the walker pair's every step at tiny sizes (the tests
# run it): two SILEO runs of 64 agent steps (budget=tiny's networks, 12-step episodes), their matching, coupling
# and evaluation on 2 episodes. Its runs, table and figure go to a fresh folder under outputs/quick/ (gitignored),
# so a quick run never meets the runs of the full budget.
defaults:
  - transfer
  - _self_

eval_episodes: 2
basis_observations: 512
train:
  - agent=sileo
  - budget=tiny
  - progress=false
  - steps=64
  - seed_steps=16
  - task.episode_length=12
  - eval_every=64
  - eval_at_start=false
  - checkpoint_every=0
  - agent.skills.pretrain_steps=32
  - agent.skills.prune_every=16
  - agent.skills.prune_buffer_size=64
  - agent.skills.num_primitives=4
  - agent.skills.max_skills=16
  - agent.skills.max_length=3
  - agent.skills.min_transitions=4

hydra:
  run:
    dir: outputs/quick/transfer/${now:%Y-%m-%d_%H-%M-%S-%f}
