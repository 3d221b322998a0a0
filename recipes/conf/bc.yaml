# Behaviour cloning: the expert drives protocol.bc_demo_steps steps and labels them all; the novice fits once.
defaults:
  - protocol: standard
  - novice: gp
  - gate: always
  - logger: csv
  - _self_

seed: 0
env:
  name: CartPole-v1
expert:
  name: pid                # pid (the paper's) | pd | lqr
collector:
  total_frames: ${protocol.bc_demo_steps}   # expert demonstration steps
  refit_every: ${protocol.bc_demo_steps}    # one fit, on all demonstrations
  execute_expert: true     # where queried, the expert's action is executed (the paper's choice)
dataset:
  max_size: 5000
  label_mode: expert       # expert | expert_and_novice (the authors' self-labelling, for faithfulness runs)
progress: true
resume: null               # a run folder to continue after a kill

hydra:
  run:
    dir: outputs/bc/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/bc/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
