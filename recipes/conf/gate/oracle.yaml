# A bound, not a method: query iff the novice's action costs more than `threshold` against the expert's label,
# which this gate reads at every step (a real expert would have to label every state); only the states it queries
# count as labels. With pace=true and a label budget: the states where the novice is most wrong, at the budget's
# schedule (what a perfectly calibrated score would pick). Fields and defaults: torchrl_devdagger.config.OracleGateConfig.
defaults:
  - oracle_schema
  - _self_

name: oracle
warmup_steps: 20
mapping: null            # the task's action mapping
threshold: 0.1           # in the label's units; pace=true scales it to keep to the budget
