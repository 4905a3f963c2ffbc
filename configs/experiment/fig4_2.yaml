# @package _global_
# Primary config of recipes/fig4_2.py (schema pgpe_rl.experiments.fig4_2.Fig42Config).
defaults:
  - /fig4_2_schema
  - _recipe
  - _self_

runs: 20             # learning runs per method, η₁ ~ N(0, 1) each
n_samples: 10        # N per iteration
horizon: 10          # T
iterations: 20
true_samples: 10000  # the extra series that follows Fig. 4.1's true-gradient path
methods: [IW-PGPE, IW-PGPE-OB]
