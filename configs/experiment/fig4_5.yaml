# @package _global_
# Primary config of recipes/fig4_5.py (schema pgpe_rl.experiments.fig4_5.Fig45Config).
# Each method runs through pgpe_rl.train.train with algo=<method> env=toy.
defaults:
  - /fig4_5_schema
  - _recipe
  - _self_

runs: 20           # batched as trials
iterations: 20     # the thesis gives no number; 20 as in Fig. 4.1–4.3
episodes: 10       # N per iteration
eval_episodes: 100
methods: [PGPE, PGPE-OB, NIW-PGPE, NIW-PGPE-OB, IW-PGPE, IW-PGPE-OB]
