# MountainCar-v0: three actions (push left, none, right); the expert pushes along the velocity
# (torchrl_devdagger.experts.MountainCarExpert). Metric: the return (-1 a step: shorter is better);
# success: the car reached the flag before the 200-step cap.
defaults:
  - task_schema
  - override /protocol@_global_.protocol: mountain_car
  - override /novice@_global_.novice: gp_task
  - _self_

name: mountain_car
env:
  id: MountainCar-v0
expert: mountain_car
in_keys: [observation]
features: {indices: [0, 1], scales: [1.0, 10.0]}   # position, velocity * 10: comparable units
symmetry: null
metric: return
success: reached_goal
