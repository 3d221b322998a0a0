# CartPole-v1 as shipped: 500-step episodes, no noise, 20 evaluation episodes.
name: standard
max_steps: 500
eval_random_action_prob: 0.0
eval_episodes: 20
train_frames: 1000
bc_demo_steps: 500
visual_bc_demo_steps: 1000   # visual IL (the paper's: 1000 expert frames)
