# @package _global_
# Primary config of recipes/fig3_4.py (schema pgpe_rl.experiments.fig3_4.Fig34Config).
defaults:
  - /fig3_4_schema
  - _recipe
  - _self_

runs: 20
episodes: [1, 2, 3, 4, 5, 7, 10, 15, 20]   # the N axis (the thesis does not list its values)
horizon: 20
gamma: 0.9
iterations: 50
inits: [[-1.6, -0.1], [-3.0, -0.1]]        # (a) good, (b) poor: μ₀ = η₀ ~ U[low, high]
std0: 1.0
lr: 0.1
step_rule: normalized   # ε = lr/‖∇Ĵ‖ (EXPERIMENTS.md's rule for the toy); fixed: ε = lr (sensitivity check)
xi: 0.1
methods: [REINFORCE, REINFORCE-OB, PGPE, PGPE-MB, PGPE-OB]
