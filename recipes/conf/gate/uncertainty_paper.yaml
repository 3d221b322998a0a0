# The paper's rule: query iff the predictive std > alpha * sqrt(outputscale + noise).
name: uncertainty
alpha: 0.7
std: predictive
prior: total
warmup_steps: 0
