# `python recipes/factoring.py --config-name factoring_quick`: both worlds at tiny sizes, seconds beyond the start
# (the tests run it): a synthetic world of 4 skills in SO(6) and a SILEO run of 64 agent steps (budget=tiny's
# networks, 12-step episodes). Its tables and figure go to a fresh folder under outputs/quick/ (gitignored).
defaults:
  - factoring
  - _self_

synthetic:
  dim: 6
  num_skills: 4
  max_length: 2            # the figure draws the walker check over the synthetic lengths: keep them equal
  targets_per_length: 2
  random_targets: 2
  points: 12
  beam_widths: [1, 4]
  hill_restarts: 1
walker:
  lengths: [1, 2]
  window: 4
  max_length: 2
  beam_width: 4
  planted_per_length: 2
  train:
    - agent=sileo
    - budget=tiny
    - progress=false
    - steps=64
    - seed_steps=16
    - task.episode_length=12
    - eval_every=0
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
    dir: outputs/quick/factoring/${now:%Y-%m-%d_%H-%M-%S-%f}
