# @package _global_
# Primary config of recipes/fig3_2.py (schema pgpe_rl.experiments.fig3_2.Fig32Config).
defaults:
  - /fig3_2_schema
  - _recipe
  - _self_

repetitions: 20   # μ₀ ~ U[init_low, init_high], averaged
probes: 50        # the thesis' "variance computed from 50 runs": 50 estimates at every iterate
episodes: 10      # N for every method (SyS: 5 symmetric pairs)
horizon: 20
gamma: 0.9
iterations: 50
init_low: -3.0
init_high: -0.1
std0: 1.0
lr: 0.1           # c of ε = c/‖∇Ĵ‖ (the thesis' value for the toy)
xi: 0.1
