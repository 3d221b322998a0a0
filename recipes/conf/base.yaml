# What the BC, vanilla DAgger and DevDAgger recipes share. Every field of every group, its default,
# allowed values and a one-line doc: the dataclasses of torchrl_devdagger/config (RecipeConfig and
# the group configs), which hydra uses as the schema here; `--cfg job` prints the composed config.
defaults:
  - recipe_schema            # torchrl_devdagger.config.RecipeConfig
  - protocol: standard       # standard | paper (cart-pole's; the other tasks pick their own); presets in torchrl_devdagger/config/env.py
  - novice: gp               # gp | gp_paper | gp_task | mlp | ensemble (the tasks beyond cart-pole pick gp_task)
  - gate: uncertainty        # uncertainty | uncertainty_paper | random | quantile | beta_mixture | always | never
  - encoder: state_estimate  # the visual novice's CNN (env.from_pixels=true): state_estimate | state_aux | paper | spectral | self_supervised
  - logger: csv              # csv | tensorboard | wandb | none
  - task: cartpole           # cartpole | continuous_cartpole | pendulum_swingup | mountain_car | lunar_lander | custom (after protocol and novice: a task picks its own)
  - _self_

env:
  crop: ${task.pixel_crop}   # the task's window for visual runs (cart-pole: follow_cart); env.crop=null: the whole frame

hydra:
  run:
    dir: outputs/${hydra:job.config_name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${hydra:job.config_name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
