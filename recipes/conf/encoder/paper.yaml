# The paper's CNN (Fig. 2; the authors' code): 4 blocks of [5x5 conv, batch norm, ReLU, 2x2 max-pool]
# with 6 channels, then 96 -> 24 -> latent, trained with the GP on the marginal likelihood only.
# Fields and defaults: torchrl_devdagger.config.EncoderConfig (its DeepKernelFit part: how it is trained).
defaults:
  - encoder_schema
  - _self_

architecture: plain          # plain | spectral_residual (distance-preserving, DUE/SNGP style)
latent_dim: 4                # the paper tried 2, 4, 8, 16
frame_differences: false     # true: the differences of consecutive frames as extra input channels
max_iterations: 200          # joint Adam steps of a deep-kernel fit (early stopping on the loss)
batch_size: 64               # frames encoded with graph per step (the MLL is over all latents)
patience: 40
