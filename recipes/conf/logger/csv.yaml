defaults:
  - logger_schema
  - _self_

backend: csv             # csv | tensorboard | wandb | none
exp_name: ${hydra:job.config_name}
