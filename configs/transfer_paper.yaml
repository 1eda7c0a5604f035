# The paper's Table 1 (section 4.4): dog-walk vs dog-run and humanoid-walk vs humanoid-run, SILEO agents of the
# 5M model, coupled and evaluated at 100k (dog) and 200k (humanoid) agent steps. GPU budgets (days on a CPU):
#   python recipes/transfer.py --config-name transfer_paper
# Typed by TransferConfig in recipes/transfer.py (method, substitute, eval_episodes... as in transfer.yaml).
defaults:
  - transfer_schema
  - _self_

train:
  - agent=sileo
  - model=5M
  - logger=wandb
  - device=cuda
  - progress=false
pairs:
  dog:
    current: dog-walk
    reference: dog-run
    train: [steps=100000, agent.skills.pretrain_steps=25000]
  humanoid:
    current: humanoid-walk
    reference: humanoid-run
    train: [steps=200000, agent.skills.pretrain_steps=50000]

hydra:
  run:
    dir: outputs/transfer_paper/seed${seed}
