# Training metrics to none (eval.csv is always written). wandb stays offline unless logger.project is set.
defaults:
  - logger_schema
backend: none
