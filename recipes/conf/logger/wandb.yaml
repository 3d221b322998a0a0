backend: wandb
exp_name: ${hydra:job.config_name}
