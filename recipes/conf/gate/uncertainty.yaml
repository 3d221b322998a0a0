# DevDAgger: query iff std > alpha * prior std (this project's default rule; see README "Results").
name: uncertainty
alpha: 0.7
std: latent              # predictive (the paper's) | latent: the noise-free std of f
prior: total             # total: sqrt(outputscale + noise) | latent: sqrt(outputscale); null: total for predictive, latent for latent
warmup_steps: 20         # the expert drives and labels the first steps (counted apart as forced labels); 0: none
fleet_budget: null       # with collector.num_envs > 1: at most this many expert queries per step over all envs (highest std / threshold first); null: no budget
