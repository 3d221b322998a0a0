# The paper's novice: constant mean, data-standardized inputs and targets (GPyTorch's defaults).
defaults:
  - gp_schema
  - _self_

kind: gp
features: paper
mirror: false               # the paper's novice: no mirrored labels
pixels:                      # a visual paper novice: the same GP on the encoder's latents
  capacity: 1000
