# The paper's rule: query iff the predictive std > alpha * sqrt(outputscale + noise).
defaults:
  - uncertainty_schema
  - _self_

name: uncertainty
alpha: 0.7
std: predictive
prior: total
