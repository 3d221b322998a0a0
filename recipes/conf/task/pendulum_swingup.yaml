# Pendulum-v1 from gymnasium's full random initial states (the pole anywhere, hanging down included):
# swing it up and hold it. Expert: energy pumping far from upright, a linear stabilizer near it
# (torchrl_devdagger.experts.PendulumSwingUpExpert). Metric: the return (gymnasium's cost, <= 0).
defaults:
  - task_schema
  - override /protocol@_global_.protocol: pendulum
  - override /novice@_global_.novice: gp_task
  - _self_

name: pendulum_swingup
env:
  id: Pendulum-v1
expert: pendulum_swingup
in_keys: [observation]
features: null               # [cos theta, sin theta, theta_dot] as they are (the GP standardizes them)
symmetry: null
metric: return
success: null
