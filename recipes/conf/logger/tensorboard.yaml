# needs tensorboard: pip install "torchrl-devdagger[tensorboard]"
defaults:
  - logger_schema
  - _self_

backend: tensorboard
exp_name: ${hydra:job.config_name}
