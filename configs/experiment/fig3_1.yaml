# @package _global_
# Primary config of recipes/fig3_1.py (schema pgpe_rl.experiments.fig3_1.Fig31Config).
defaults:
  - /fig3_1_schema
  - _recipe
  - _self_

runs: 100
episodes: 100
horizons: [10, 50]   # the thesis does not say which T the figure uses: both panels
gammas: [0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99]
mean: -1.5
std: 1.0
xi: 0.1
mb_warmup: 100
methods: [REINFORCE, REINFORCE-OB, PGPE, PGPE-MB, PGPE-OB]
