# Expert demonstrations (behaviour cloning): the expert acts and labels every step.
defaults:
  - always_schema
  - _self_

name: always
