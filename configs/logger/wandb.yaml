# Training metrics to wandb (eval.csv is always written). wandb stays offline unless logger.project is set.
defaults:
  - logger_schema
backend: wandb
