# (b) The paper's CNN plus an auxiliary head regressing the simulator's state (theta*100,
# theta_dot*10) from the latent: privileged information, used only at training time.
defaults:
  - paper
  - _self_
state_weight: 1.0
