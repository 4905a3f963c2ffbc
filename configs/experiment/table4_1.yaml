# @package _global_
# Primary config of recipes/table4_1.py (schema pgpe_rl.experiments.table4_1.Table41Config).
defaults:
  - /table4_1_schema
  - _recipe
  - _self_

trials: 100
n_samples: 10
sampler: [-1.6, 1.0]
targets: [[-1.5, 0.5], [-0.8, 0.5], [-0.1, 0.5]]
