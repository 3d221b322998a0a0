# EnsembleDAgger-style novice: 5 small MLPs on bootstrap resamples; acts with their mean, std = their spread.
# Seeded from the run's seed. State inputs only (not with env.from_pixels=true). Pair it with
# gate=quantile: it writes no prior std for the uncertainty gate.
kind: ensemble
features: paper          # paper: theta*100, theta_dot*10 | state: all four (x, x_dot unscaled)
members: 5               # MLPs, >= 2
num_cells: [32, 32]      # hidden sizes of each member
epochs: 200              # full-batch Adam steps per refit, from the current weights
lr: 3.0e-3
mirror: true             # also train on (-x, -u) for each label: the task's odd symmetry, no extra query
