# @package _global_
# Primary config of recipes/fig4_12.py (schema pgpe_rl.experiments.fig4_12.Fig412Config):
# Figs 4.12-4.13, the 4-DoF humanoid reach (thesis §4.3.3). Training settings (N, T, γ, ε, η₀, τ₀)
# come from configs/env/reach_4dof.yaml and configs/algo/<method>.yaml.
defaults:
  - /fig4_12_schema
  - _recipe
  - _self_

env: reach_4dof
methods: [iw_reinforce_ob, niw_pgpe_ob, pgpe_ob, iw_pgpe_ob]
# Not in the text we have: 50, the iteration whose policy Fig 4.13 shows as the learned one.
iterations: 50
episodes: 3
trials: 10
eval_episodes: 50
eval_every: 5
film_method: iw_pgpe_ob
film_steps: [0, 1, 2, 3, 4, 6, 10, 20, 100]
camera: front
