# @package _global_
# Primary config of recipes/fig4_1.py (schema pgpe_rl.experiments.fig4_1.Fig41Config).
defaults:
  - /fig4_1_schema
  - _recipe
  - _self_

trials: 10000        # M
n_samples: 10        # N per iteration
horizon: 10          # T
iterations: 20
true_samples: 10000  # on-policy samples of the "true" gradient
eta0: null           # null: one draw from N(0, 1)
tau0: 1.0
update_blocks: rho   # rho: ρ = (η, τ) moves along the true gradient; eta: only η (the literal ∇η J)
