# The label-efficiency benchmark: task score against expert labels, per way of choosing what to label, at equal
# hard budgets (collector.label_budget). `python recipes/label_efficiency/label_efficiency.py` runs it; every field
# below is a hydra override, e.g.
#   python recipes/label_efficiency/label_efficiency.py tasks=[cartpole] seeds=3
#   python recipes/label_efficiency/label_efficiency.py quick=true out=outputs/label_efficiency_quick   # smoke run
tasks: [cartpole, pendulum_swingup, mountain_car, lunar_lander, cartpole_pixels]   # task configs (recipes/conf/task), or cartpole_pixels (the visual novice); cart-pole runs the paper protocol
arms: [uncertainty, decision, uncertainty_paced, decision_paced, random, random_paced, quantile, ensemble, ensemble_random, ensemble_paced, bc, dagger]   # utils.ARMS; random_paced: the random control at the budget's count
arms_by_task:              # a task's own arms instead of `arms` (each list holds random)
  cartpole_pixels: [uncertainty, uncertainty_paced, decision_paced, random]   # a pixel cell is a visual DevDAgger run, minutes each
budgets:                   # expert labels per run, per task: from far below the expert to at it
  cartpole: [2, 4, 8, 16]
  pendulum_swingup: [25, 50, 100, 200]
  mountain_car: [6, 12, 25, 50, 100, 200]   # 6 and 12 since restart_collapsed: random is at 0.8-0.9 from 25 on
  lunar_lander: [50, 100, 200, 400]
  cartpole_pixels: [2, 4, 8, 16]   # the state-estimate novice (the default visual novice)
warmup_fraction: 0.25      # the gated arms' warm-up: this share of the budget (rounded down), the same for each
seeds: 5                   # training seeds per cell; paired: every arm and budget uses the same seeds
first_seed: 0
target: 0.9                # the normalized score whose label cost is reported
workers: 2                 # parallel runs (processes), `threads` cores each
threads: 1
quick: false               # true: 2 budgets, 1 seed, 120 steps, 2 evaluation episodes: checks the pipeline, not the method
figures: true
verify: false              # true: re-run `verify_cells` cells of `reference` from scratch (under out/verify) and say which match
verify_cells: 3
reference: docs/label_efficiency/default/label_efficiency.json   # the cells of the default novices (docs/label_efficiency/README.md)
overrides: []             # hydra overrides of the recipe added to every run, e.g. [novice.outputscale_lower_bound=0.5]; not the fields each cell sets (utils.CONTROLLED)
reuse: []                  # label_efficiency.csv files of earlier runs: their cells are taken as they are, not run again (a row run with other `overrides` is refused)
out: outputs/label_efficiency   # label_efficiency.{csv,md,json}, figures/<task>.png, runs/<task>/<arm>/b<K>/seed<s>/

hydra:
  run:
    dir: ${out}
  output_subdir: null
  job:
    chdir: false
