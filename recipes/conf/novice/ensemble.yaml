# EnsembleDAgger-style novice: 5 small MLPs on bootstrap resamples; acts with their mean, std = their spread.
# Seeded from the run's seed. State inputs only. Pair it with gate=quantile: it writes no prior std.
# Fields: torchrl_devdagger.config.EnsembleNoviceConfig.
defaults:
  - ensemble_schema
  - _self_

kind: ensemble
features: null               # the task's feature step (task.features; cart-pole: paper)
mirror: null                 # also train on (-x, -u) for each label where the task is odd (task.symmetry): no extra query
