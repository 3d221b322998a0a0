# Decision-aware: query iff the posterior probability that the novice's action is wrong exceeds p
# (two actions: Phi(-|mu| / sigma); K actions: the top-two margin; continuous: P(|f - mu| > tolerance)).
# Fields and defaults: torchrl_devdagger.config.DecisionGateConfig; mapping null = the task's action mapping.
defaults:
  - decision_schema
  - _self_

name: decision
warmup_steps: 20
p: 0.1
mapping: null
std: latent
tolerance: 0.1
units: probability          # the score gate.pace=true moves its threshold on: probability (log P(wrong)) or margin (log(sigma / margin))
