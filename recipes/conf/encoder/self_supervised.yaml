# (c) The paper's CNN plus a self-supervised latent loss that needs no ground-truth state.
defaults:
  - paper
  - _self_
ssl_weight: 1.0
