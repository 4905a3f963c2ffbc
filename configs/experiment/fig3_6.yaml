# @package _global_
# Primary config of recipes/fig3_6.py (schema pgpe_rl.experiments.fig3_6.Fig36Config).
defaults:
  - /fig3_6_schema
  - _recipe
  - _self_

trials: 10
episodes: 100        # N (the SyS methods: 50 symmetric pairs)
eval_episodes: 100
iterations: 200      # not given in the thesis: what fits the 10-minute budget on 2 cores
eval_every: 10
# c of ε = c/‖∇Ĵ‖. The thesis gives none for cart-pole; with the env config's 0.1 no method moves
# off the initial return in 100 iterations (forces of tens of N are needed, η₀ ~ N(0, 1)):
# 10 is the smallest of {0.1, 1, 3, 10} that learns visibly within the budget. Same for all.
lr: 10.0
methods: [reinforce, reinforce_ob, pgpe, pgpe_mb, pgpe_ob, pgpe_mb_sys, pgpe_ob_sys]
