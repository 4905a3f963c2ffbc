# @package _global_
# Primary config of recipes/fig4_9.py (schema pgpe_rl.experiments.fig4_9.Fig49Config):
# Figs 4.9-4.11, the 2-DoF humanoid reach (thesis §4.3.3). Training settings (N, T, γ, ε, η₀, τ₀)
# come from configs/env/reach_2dof.yaml and configs/algo/<method>.yaml.
defaults:
  - /fig4_9_schema
  - _recipe
  - _self_

env: reach_2dof
methods: [iw_reinforce_ob, niw_pgpe_ob, pgpe_ob, iw_pgpe_ob]
# Not in the text we have: 50, the iteration whose policy the thesis shows as the learned one
# (Figs 4.10, 4.11); only the 9-DoF task is said to run longer.
iterations: 50
episodes: 3
trials: 10
eval_episodes: 50
eval_every: 5          # an evaluation costs 30 training iterations' MuJoCo steps
trace_iterations: [20] # Fig 4.10: initial, 20 and the final (50) IW-PGPE-OB policies
film_method: iw_pgpe_ob
film_steps: [0, 1, 2, 3, 4, 6, 10, 20, 100]
camera: side
