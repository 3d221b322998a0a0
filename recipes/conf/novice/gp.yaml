# The exact-GP novice tuned for cart-pole (docs/results.md): a linear mean through the origin in fixed
# units, mirror labels. Fields and defaults: torchrl_devdagger.config.GPNoviceConfig (its GPConfig part
# are GPPolicy's options); novice=gp_paper is the paper's novice.
defaults:
  - gp_schema
  - _self_

kind: gp
features: paper              # paper: theta*100, theta_dot*10 | state: all four (x, x_dot unscaled)
mean: linear                 # constant (the paper's) | linear: extrapolates like the near-linear experts
mean_bias: false             # linear mean through the origin (the experts are odd in the state)
mirror: true                 # also condition on (-x, -u) for each label: the task's odd symmetry, no extra query
input_normalization: none    # the fixed feature scaling above is the GP's unit
target_scale: 0.004          # fixed target unit (the PID's commands have std ~4e-3)
initial_lengthscale: [2.0, 4.0]   # in feature units (theta*100, theta_dot*10)
lengthscale_lower_bound: 1.0
lengthscale_upper_bound: 100.0
lengthscale_prior: null      # no lengthscale prior (default: log-normal around sqrt(d) standardized units)
initial_noise: 0.1
fit_iterations: 50
warm_fit_iterations: 50
pixels:                      # overrides for a visual novice (env.from_pixels=true): the GP lives on the encoder's latents
  mean: constant             # the latent has no fixed sign convention: no odd linear mean
  mean_bias: true
  input_normalization: data  # latents standardized at each refit
  initial_lengthscale: null
  lengthscale_lower_bound: 0.05   # standardized latent units
  lengthscale_upper_bound: 20.0
  lengthscale_prior: default
  capacity: 2000             # with the mirror: twice the labels of a 1000-step run
  fit_subset: 500            # hyperparameters on the exact MLL of 500 random points; predictions still use all of them
