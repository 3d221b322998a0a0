# An exact-GP novice for any task: standardized inputs and targets, a linear mean with an offset, no
# mirrored labels. The tasks beyond cart-pole pick it (their yaml's defaults); novice=gp is the
# cart-pole-tuned one. Fields and defaults: torchrl_devdagger.config.GPNoviceConfig.
defaults:
  - gp_schema
  - _self_

kind: gp
features: null               # the task's feature step (task.features)
mean: linear
mean_bias: true
mirror: false
input_normalization: data
target_scale: null           # targets standardized at each fit
initial_lengthscale: null
fit_iterations: 50
warm_fit_iterations: 20
restart_collapsed: true      # an output stuck explaining everything as noise is re-fitted afresh (kept if its MLL is higher)
constant_outputs: prior      # an output whose labels are all equal keeps the prior's std (docs/gp-policy.md#fitting); fit: the library's default
fit_subset: 500              # hyperparameters on the exact MLL of 500 random points; predictions use all of them
pixels:                      # a visual novice: the GP on the encoder's latents
  mean: constant
  capacity: 3000
  fit_subset: 500
