# Vanilla DAgger: the expert acts with probability gamma**i and labels every visited state.
defaults:
  - base
  - override gate: beta_mixture
  - _self_
