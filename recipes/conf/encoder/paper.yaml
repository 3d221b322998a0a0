# The paper's CNN (Fig. 2; the authors' code): 4 blocks of [5x5 conv, batch norm, ReLU, 2x2 max-pool]
# with 6 channels, then 96 -> 24 -> latent, trained with the GP on the marginal likelihood only.
architecture: plain          # plain | spectral_residual (distance-preserving, DUE/SNGP style)
latent_dim: 4                # the paper tried 2, 4, 8, 16
blocks: 4
channels: 6
state_weight: 0.0            # > 0: auxiliary head regressing the ground-truth state (theta*100, theta_dot*10)
ssl_weight: 0.0              # > 0: self-supervised latent loss (no ground-truth state needed)
feature_lr: 3.0e-3           # Adam, encoder
gp_lr: 1.0e-2                # Adam, GP hyperparameters
max_iterations: 200          # joint Adam steps of a deep-kernel fit (early stopping on the loss)
batch_size: 64               # frames encoded with graph per step (the MLL is over all latents)
patience: 40
train_feature: growth        # growth: refit the encoder when the dataset grew by feature_growth | always | never
feature_growth: 1.5
