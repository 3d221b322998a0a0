# DevDAgger: query iff std > alpha * prior std, with this project's choices (docs/results.md).
# Fields and defaults: torchrl_devdagger.config.UncertaintyGateConfig; gate=uncertainty_paper is the paper's rule.
defaults:
  - uncertainty_schema
  - _self_

name: uncertainty
alpha: 0.7
std: latent              # predictive (the paper's) | latent: the noise-free std of f
prior: total             # total: sqrt(outputscale + noise) | latent: sqrt(outputscale) | heldout: the std of the
                         # novice's held-out errors after each refit (leave-one-out; docs/dagger-loop.md#gates)
warmup_steps: 20         # the expert drives and labels the first steps (counted apart as forced labels)
