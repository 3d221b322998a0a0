# The paper's Table 1, reproduced, plus the standard-protocol table and stronger baselines.
# `python recipes/table1/table1.py` runs it; every field below is a hydra override, e.g.
#   python recipes/table1/table1.py protocol=paper seeds=2 methods=[state_il,state_devdagger]
#   python recipes/table1/table1.py quick=true            # a smoke run of every row (a few minutes)
protocol: both             # paper | standard | both: the protocols of the Table 1 rows
methods:                   # the rows of the paper's Table 1 (recipes/table1/utils.py: METHODS), expert and random first
  - expert
  - random
  - state_il
  - state_devdagger
  - visual_il
  - visual_dagger_0.995
  - visual_dagger_0.999
  - visual_devdagger
extra_methods:             # rows beyond the paper, under extra_protocol only ([] for none)
  - state_random_gate
  - state_thrifty
  - state_ensemble
  - visual_random_gate
  - visual_thrifty
  - visual_thrifty_budget
  - visual_devdagger_paper_encoder
  - visual_devdagger_spectral
  - visual_devdagger_self_supervised
extra_protocol: paper      # paper | standard | both
seeds: 5                   # training seeds of each Table 1 row (seed s evaluates on its own disjoint seeds)
extra_seeds: 3             # training seeds of each extra row
first_seed: 0
trials: null               # evaluation episodes per seed; null: the protocol's (paper 10, standard 20)
device: cpu                # cpu | cuda: where the novices live
workers: 2                 # parallel runs (processes); each uses `threads` cores
threads: 1
quick: false               # true: tiny budgets (60 collection steps, 1 seed, 2 trials): checks the pipeline, not the method
rerun: false               # true: rerun rows whose results exist (otherwise they are reused)
keep_checkpoints: false    # keep each finished run's checkpoints (a visual run's are hundreds of MB)
curve_points: [0.02, 0.05, 0.1, 0.3]   # learning curves: evaluate each novice at these fractions of its collection budget
curve_episodes: 5          # evaluation episodes per curve point
curve_protocol: paper      # paper | standard | both: the protocols with learning curves (a standard-protocol curve of a visual novice costs minutes)
figures: true              # Fig. 5, Fig. 7, learning curves, query rate (PNG beside the tables)
out: outputs/table1        # tables, figures and runs (runs/<protocol>/<method>/seed<s>/)

hydra:
  run:
    dir: ${out}
  output_subdir: null
  job:
    chdir: false
