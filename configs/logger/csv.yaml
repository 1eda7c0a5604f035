# Training metrics to csv (eval.csv is always written). wandb stays offline unless logger.project is set.
defaults:
  - logger_schema
backend: csv
