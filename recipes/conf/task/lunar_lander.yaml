# LunarLander-v3 with continuous=True (a 2-d action: main and lateral engines), gymnasium's own heuristic
# controller as the expert (torchrl_devdagger.experts.LunarLanderHeuristicExpert). Needs Box2D:
# pip install "torchrl-devdagger[box2d]". Metric: the return; success: return >= 200 (a landing).
defaults:
  - task_schema
  - override /protocol@_global_.protocol: lunar_lander
  - override /novice@_global_.novice: gp_task
  - _self_

name: lunar_lander
env:
  id: LunarLander-v3
  continuous: true
expert: lunar_lander_heuristic
in_keys: [observation]
features: null
symmetry: null
metric: return
success: {return_at_least: 200}
