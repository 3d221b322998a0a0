# Control: query at random (set gate.rate to another gate's measured query rate, and the same warm-up).
defaults:
  - random_schema
  - _self_

name: random
rate: 0.03
