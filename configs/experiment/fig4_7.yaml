# @package _global_
# Primary config of recipes/fig4_7.py (schema pgpe_rl.experiments.fig4_7.Fig47Config).
# The thesis' setup of §4.3.2; each method is configs/algo/<name>.yaml on env=mountain_car.
defaults:
  - /fig4_7_schema
  - _recipe
  - _self_

methods: [tiw_enac, iw_reinforce_ob, r3, pgpe_ob, niw_pgpe_ob, iw_pgpe, iw_pgpe_ob]
trials: 10
episodes: 10
iterations: 100   # the axis of Fig 4.7 is not in the text; 100 fits 10 minutes on 2 cores
eval_every: 5     # evaluating less often does not change training (counter-based seeds)
eval_episodes: 100
overrides: []
