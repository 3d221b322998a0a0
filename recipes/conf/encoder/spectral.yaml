# (a) A spectral-normalized residual encoder: distance-preserving features (DUE/SNGP), so frames
# unlike the training frames map away from the training latents.
defaults:
  - paper
  - _self_
architecture: spectral_residual
