# Cart-pole (CartPole-v1, two actions) with the paper's PID expert: the default task. Fields and defaults:
# torchrl_devdagger.config.TaskConfig. The protocol (standard | paper) and the novice stay the recipe's defaults.
defaults:
  - task_schema
  - _self_

name: cartpole
env:
  id: CartPole-v1
expert: pid                  # pid | pd | lqr (or expert.name=...)
in_keys: [observation]
features: paper              # theta*100, theta_dot*10 (the paper's); state: all four
symmetry: cartpole           # odd: (-x, -u) is a valid label too (novice.mirror)
metric: balanced_duration    # steps balanced (= the return: reward 1 a step)
success: null
pixel_crop: follow_cart      # env.crop of visual runs: a 200 x 200 window around the cart (docs/visual.md)
