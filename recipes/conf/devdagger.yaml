# DevDAgger: the GP novice acts; the expert is queried only where the GP is uncertain (gate=uncertainty).
defaults:
  - base
  - _self_
