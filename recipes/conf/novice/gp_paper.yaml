# The paper's novice: constant mean, data-standardized inputs and targets (GPyTorch defaults).
kind: gp
features: paper
mean: constant
mean_bias: true
mirror: false
input_normalization: data
target_scale: null
initial_lengthscale: null
lengthscale_bounds: [1.0e-3, null]
lengthscale_prior: default
initial_noise: 0.01
noise_lower_bound: 1.0e-4
condition_online: true
capacity: 5000
fit_iterations: 100
warm_fit_iterations: 5
pixels:                      # a visual paper novice: the same GP on the encoder's latents
  capacity: 1000
