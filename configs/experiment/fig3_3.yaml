# @package _global_
# Primary config of recipes/fig3_3.py (schema pgpe_rl.experiments.fig3_3.Fig33Config).
defaults:
  - /fig3_3_schema
  - _recipe
  - _self_

runs: 20              # paths per start; the thesis draws one (run 0 is drawn bold)
episodes: 10
horizon: 10
gamma: 0.9
iterations: 50
eta0: [-1.6, -0.8, -0.1]
tau0: 1.0
lr: 0.1
step_rule: normalized   # ε = lr/‖∇Ĵ‖ (EXPERIMENTS.md's rule for the toy); fixed: ε = lr (sensitivity check)
xi: 0.1
methods: [PGPE-MB, PGPE-OB]
eta_range: [-2.4, 0.6]
tau_range: [0.05, 1.6]
grid: [121, 63]
near: 0.2
