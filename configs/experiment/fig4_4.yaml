# @package _global_
# Primary config of recipes/fig4_4.py (schema pgpe_rl.experiments.fig4_4.Fig44Config).
defaults:
  - /fig4_4_schema
  - _recipe
  - _self_

target: [-0.8, 0.5]   # ρ where the gradient is estimated
sampler: [-1.6, 1.0]  # ρ′ that drew the N′ reused samples
n_samples: 10         # N′
seeds: 20
true_samples: 10000   # on-policy samples of the true gradient
methods: [NIW-PGPE, IW-PGPE, IW-PGPE-OB]
