# A plain MLP novice trained by TorchRL's BCLoss (MSE on the expert's command). Fields: torchrl_devdagger.config.MLPNoviceConfig.
defaults:
  - mlp_schema
  - _self_

kind: mlp
features: null               # the task's feature step (task.features; cart-pole: paper)
