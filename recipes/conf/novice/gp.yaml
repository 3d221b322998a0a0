# Exact-GP novice (torchrl_devdagger.modules.GPPolicy). The defaults are what reached the targets
# of the state-based issue (README "Results"); `novice=gp_paper` is the paper's novice.
kind: gp
features: paper              # paper: theta*100, theta_dot*10 | state: all four (x, x_dot unscaled)
mean: linear                 # constant (the paper's) | linear: extrapolates like the near-linear experts
mean_bias: false             # linear mean through the origin (the experts are odd in the state)
mirror: true                 # also condition on (-x, -u) for each label: the task's odd symmetry, no extra query
input_normalization: none    # none: the fixed feature scaling above is the GP's unit | data: standardize at fit time
target_scale: 0.004          # fixed target unit (the PID's commands have std ~4e-3) | null: standardize at fit time
initial_lengthscale: [2.0, 4.0]   # in feature units (theta*100, theta_dot*10)
lengthscale_bounds: [1.0, 100.0]
lengthscale_prior: none      # none | default (log-normal around sqrt(d) standardized units)
initial_noise: 0.1
noise_lower_bound: 1.0e-4
condition_online: true       # condition on each label the moment it is taken (hyperparameters refit per batch)
capacity: 5000
fit_iterations: 50
warm_fit_iterations: 50
fit_subset: null             # hyperparameter fits on all points (the posterior always uses all of them)
max_exact_points: null       # null: always the exact GP | an int: above that many points, a sparse SGPR GP (O(n M^2) fit/cache, O(M^2) per query)
inducing_points: 512         # M, inducing inputs of the sparse GP (k-means++ seeded from the data, then fitted); <= max_exact_points
pixels:                      # overrides for a visual novice (env.from_pixels=true): the GP lives on the encoder's latents
  mean: constant             # the latent has no fixed sign convention: no odd linear mean
  mean_bias: true
  input_normalization: data  # latents standardized at each refit
  initial_lengthscale: null
  lengthscale_bounds: [0.05, 20.0]   # standardized latent units
  lengthscale_prior: default
  capacity: 2000             # with the mirror: twice the labels of a 1000-step run
  fit_subset: 500            # hyperparameters (GP-only and joint deep-kernel fits) on the exact MLL of 500 random points: O(500^3) not O(n^3); predictions still exact on all n
