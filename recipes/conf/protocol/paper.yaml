# The paper's Table 1 protocol (../shared/PROTOCOLS.md): 100-step episodes, 10 x 100 training
# steps, evaluation noise 0.2 (a uniform random action replaces the policy's), 10 trials a seed.
name: paper
max_steps: 100
eval_random_action_prob: 0.2
eval_episodes: 10
train_frames: 1000
bc_demo_steps: 200
visual_bc_demo_steps: 1000   # visual IL (the paper's: 1000 expert frames)
