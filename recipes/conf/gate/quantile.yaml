# ThriftyDAgger-style budget: query iff the std is in the top `rate` of the stds of the last `window` steps.
name: quantile
rate: 0.03               # target query rate in (0, 1]; the table copies DevDAgger's measured rate here
std: latent              # predictive: "scale" | latent: "latent_scale" (the ensemble novice writes the same std to both)
window: 200              # gate calls (all envs of each) in the running quantile's history
min_history: 10          # query every step until this many stds have been seen
warmup_steps: 20         # the expert drives and labels the first steps (counted apart as forced labels); 0: none
fleet_budget: null       # with collector.num_envs > 1: at most this many expert queries per step over all envs (highest std / threshold first); null: no budget
