# Your own task: any callable returning a TorchRL env, and any callable returning a TensorDict module
# (the expert; it writes "expert_action", or "action" like any TorchRL actor). See docs/tasks.md:
#   python recipes/devdagger/devdagger.py task=custom task.env._target_=my_module.make_env \
#       task.expert._target_=my_module.make_expert protocol.max_steps=200
# Keyword arguments of your factories: +task.env.<name>=<value>, +task.expert.<name>=<value>.
defaults:
  - task_schema
  - override /novice@_global_.novice: gp_task
  - _self_

name: custom
env:
  _target_: ???
expert:
  _target_: ???
in_keys: [observation]
features: null
symmetry: null
metric: return
success: null
