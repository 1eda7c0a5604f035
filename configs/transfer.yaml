# recipes/transfer.py: skill transfer and task distance, the paper's Table 1 (section 4.4). Typed by
# TransferConfig in recipes/transfer.py. The default is the pair this CPU can train: walker-walk (current) vs
# walker-run (reference), SILEO at a CPU-small budget (3000 agent steps, minutes per run); runs trained here go
# to <output dir>/<task> and are resumed or reused by a second call. --config-name transfer_paper has the
# paper's dog and humanoid pairs at their budgets (a GPU).
defaults:
  - transfer_schema
  - _self_

seed: 1
method: gale_shapley
substitute: both
eval_episodes: 10        # episodes of the uncoupled and coupled evaluations (the train list has its own)
basis_observations: 4096
train:
  - agent=sileo
  - model=1M
  - logger=csv
  - progress=false
  - steps=3000
  - seed_steps=500
  - eval_every=1500
  - eval_at_start=false
  - eval_episodes=2
  - checkpoint_every=1000
  - num_threads=1
  - task.episode_length=250
  - agent.num_samples=64
  - agent.num_elites=8
  - agent.num_pi_trajs=4
  - agent.iterations=2
  - agent.batch_size=32
  - agent.skills.pretrain_steps=1500
  - agent.skills.prune_every=500
  - agent.skills.prune_buffer_size=3000
  - agent.skills.max_skills=64
pairs:
  walker:
    current: walker-walk
    reference: walker-run
    current_run: null     # a trained run's folder; null: trained here, in <output dir>/<task>
    reference_run: null
    train: []             # extra train overrides for this pair

hydra:
  run:
    dir: outputs/transfer/seed${seed}
