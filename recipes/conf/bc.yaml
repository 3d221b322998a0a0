# Behaviour cloning: the expert drives protocol.bc_demo_steps steps and labels them all; the novice fits once.
defaults:
  - base
  - override gate: always
  - _self_

collector:
  total_frames: bc_demo    # the protocol's demonstrations: bc_demo_steps (state) or visual_bc_demo_steps (pixels)
  refit_every: bc_demo     # one fit, on all demonstrations
