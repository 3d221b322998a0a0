# Cart-pole with a continuous force in [-1, 1] (torchrl_devdagger/ContinuousCartPole-v1), the same PID expert.
defaults:
  - task_schema
  - _self_

name: continuous_cartpole
env:
  id: ContinuousCartPole-v1
expert: pid
in_keys: [observation]
features: paper
symmetry: cartpole
metric: balanced_duration
success: null
