# Vanilla DAgger: the expert acts with probability gamma**i and labels every visited state.
defaults:
  - protocol: standard
  - novice: gp
  - gate: beta_mixture
  - logger: csv
  - _self_

seed: 0
env:
  name: CartPole-v1
expert:
  name: pid                # pid (the paper's) | pd | lqr
collector:
  total_frames: null       # null: the protocol's
  refit_every: 30
  execute_expert: true     # where queried, the expert's action is executed (the paper's choice)
dataset:
  max_size: 5000
  label_mode: expert       # expert | expert_and_novice (the authors' self-labelling, for faithfulness runs)
progress: true
resume: null               # a run folder to continue after a kill

hydra:
  run:
    dir: outputs/dagger/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/dagger/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
