# Vanilla DAgger: the expert acts with probability gamma**i and labels every visited state.
defaults:
  - beta_mixture_schema
  - _self_

name: beta_mixture
gamma: 0.995
