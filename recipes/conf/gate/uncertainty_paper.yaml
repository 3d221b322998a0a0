# The paper's rule: query iff the predictive std > alpha * sqrt(outputscale + noise).
name: uncertainty
alpha: 0.7
std: predictive
prior: total
warmup_steps: 0
fleet_budget: null       # with collector.num_envs > 1: at most this many expert queries per step over all envs (highest std / threshold first); null: no budget
