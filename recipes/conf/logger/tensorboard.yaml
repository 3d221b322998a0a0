backend: tensorboard
exp_name: ${hydra:job.config_name}
