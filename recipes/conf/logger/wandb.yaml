# needs wandb (pip install wandb) and a wandb login
defaults:
  - logger_schema
  - _self_

backend: wandb
exp_name: ${hydra:job.config_name}
