# @package _global_
# Primary config of recipes/fig4_3.py (schema pgpe_rl.experiments.fig4_3.Fig43Config).
defaults:
  - /fig4_3_schema
  - _recipe
  - _self_

starts: [-1.6, -0.8, -0.1]    # η₁; τ₁ = tau0
tau0: 1.0
settings: [[10, 20], [1, 200]]  # (N, iterations)
methods: [NIW-PGPE, IW-PGPE, IW-PGPE-OB]
repeats: 20                     # paths per start: the first is drawn boldly (the thesis draws one)
grid_eta: [-2.2, 0.4, 53]       # (low, high, points) of the contour grid
grid_tau: [0.05, 1.5, 30]
grid_episodes: 2000
vicinity: 0.1                   # J ≥ J* − 0.1 (J* − J_min): the vicinity of the maximum
