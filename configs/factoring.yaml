# Factoring-based planning (paper section 3.4): what a beam search over skill sequences finds, on a
# synthetic rotation world and on the skills of a SILEO agent trained on walker-walk. Typed by FactoringConfig in
# recipes/factoring.py; `python recipes/factoring.py walker.run=<run_dir>` uses a trained run instead of training.
defaults:
  - factoring_schema
  - _self_

seed: 0
plot: true
num_threads: 1           # torch threads (the machine's other core steps the walker env while training)
synthetic:
  dim: 25                  # rotations of SO(25): observations in R^24, as walker's
  num_skills: 16
  skill_angle: 1.0         # geodesic distance of each skill rotation from the identity
  max_length: 4            # planted lengths 1..4; sequences searched up to 4 skills
  targets_per_length: 16
  random_targets: 16
  noise_angle: 0.1         # noisy targets: planted product times a random rotation this far from the identity
  points: 48               # matched start/goal observations per fitted target
  observation_noise: 0.01  # std of the goal observations' noise (start observations are standard normal)
  beam_widths: [1, 4, 16, 64]
  hill_restarts: 4
walker:
  enabled: true
  run: null                # run_dir of a trained SILEO run (holding checkpoint/); null trains the run below
  lengths: [1, 2, 3, 4]    # agent steps between start and goal observations
  window: 32               # matched pairs per fitted target (consecutive starts of one episode)
  max_length: 4
  beam_width: 64
  planted_per_length: 16
  train:                   # a small SILEO run (about 3 CPU minutes here): composed from configs/train.yaml
    - agent=sileo
    - model=1M
    - logger=none
    - progress=false
    - steps=1200
    - seed_steps=200
    - eval_every=0
    - checkpoint_every=0
    - num_threads=1
    - task.episode_length=250
    - agent.num_samples=64
    - agent.num_elites=8
    - agent.num_pi_trajs=4
    - agent.iterations=2
    - agent.batch_size=32
    - agent.skills.pretrain_steps=800
    - agent.skills.prune_every=200
    - agent.skills.prune_buffer_size=1200
    - agent.skills.num_primitives=8
    - agent.skills.max_skills=64
