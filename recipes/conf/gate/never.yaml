# The novice alone: no labels.
defaults:
  - never_schema
  - _self_

name: never
