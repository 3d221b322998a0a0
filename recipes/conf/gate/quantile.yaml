# ThriftyDAgger-style budget: query iff the std is in the top `rate` of the stds of the last `window` steps.
# Fields and defaults: torchrl_devdagger.config.QuantileGateConfig.
defaults:
  - quantile_schema
  - _self_

name: quantile
rate: 0.03               # target query rate in (0, 1]; the table copies DevDAgger's measured rate here
std: latent              # predictive: "scale" | latent: "latent_scale" (the ensemble novice writes the same std to both)
warmup_steps: 20
