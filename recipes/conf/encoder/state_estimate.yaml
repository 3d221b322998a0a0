# (d) The state-estimate novice: the paper's CNN trained by regression onto the simulator's scaled
# state (task.features: theta*100, theta_dot*10 for cart-pole) on every frame the run has seen, and
# the GP on that estimate with the state novice's options (kernel, linear mean, fixed units). The
# state is privileged information: free in simulation, not an expert label.
defaults:
  - paper
  - _self_
objective: state_estimate
estimator_steps: 200         # Adam steps per encoder fit (warm-started)
estimator_batch_size: 64
estimator_lr: 1.0e-3
estimator_shift: 0           # random sideways shift of each training frame stack, up to this many pixels (0: none)
feature_growth: 1.5          # an encoder fit when the frames seen grew 1.5x (and at the first refit)
estimator_steps_per_frame: 1.5   # a fit runs longer where needed so that the run's steps reach 1.5 per frame seen (BC's single fit)
members: 1                   # K >= 2: an ensemble of K encoders on bootstrap resamples; the GP's std adds their spread
