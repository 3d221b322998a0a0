# Vanilla DAgger: the expert acts with probability gamma**i and labels every visited state.
name: beta_mixture
gamma: 0.995
