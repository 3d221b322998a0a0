# A bound, not a method: query where the novice's action costs the most against the expert's label, which this gate
# reads at every step (a real expert would have to label every state); only the states it queries count as labels.
# Paced to a label budget: the costliest mistakes first, at the budget's schedule (what a perfectly calibrated score
# would pick). Fields and defaults: torchrl_devdagger.config.OracleGateConfig.
defaults:
  - oracle_schema
  - _self_

name: oracle
warmup_steps: 20
pace: true               # threshold=null needs it: the pacing lowers the largest cost seen until the budget is spent
mapping: null            # the task's action mapping
threshold: null          # the largest cost seen so far (scale-free); a number: a fixed cost in the label's units
