# @package _global_
# Primary config of recipes/fig4_14.py (schema pgpe_rl.experiments.fig4_14.Fig414Config):
# Figs 4.14-4.15, the 9-DoF humanoid reach (thesis §4.3.3), 400 iterations. Training settings
# come from configs/env/reach_9dof.yaml and configs/algo/<method>.yaml.
defaults:
  - /fig4_14_schema
  - _recipe
  - _self_

env: reach_9dof
methods: [iw_reinforce_ob, niw_pgpe_ob, pgpe_ob, iw_pgpe_ob, truncated_iw_pgpe_ob]
iterations: 400
episodes: 3
trials: 10
eval_episodes: 50
# 9 evaluations (0, 50, ..., 400): each is 10^5 MuJoCo steps, 30 training iterations' worth;
# the training alone is 6·10^6 steps (5 methods × 400 iterations × 30 episodes × 100 steps)
eval_every: 50
film_method: truncated_iw_pgpe_ob
film_steps: [0, 1, 2, 3, 4, 6, 10, 20, 100]
camera: front
