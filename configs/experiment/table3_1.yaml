# @package _global_
# Primary config of recipes/table3_1.py (schema pgpe_rl.experiments.table3_1.Table31Config).
defaults:
  - /table3_1_schema
  - _recipe
  - _self_

runs: 100
episodes: 100             # N per estimate; the SyS methods use N/2 symmetric pairs (§3.4.1)
reference_episodes: 1000  # the thesis' "N = 1000" bias reference (literal reading, in the JSON)
horizons: [10, 50]
gamma: 0.9
mean: -1.5                # μ = η
std: 1.0                  # σ = τ
xi: 0.1                   # the thesis gives no ξ; 0.1 as in Sehnke et al.'s PGPE code
mb_warmup: 100            # PGPE-MB: moving-average state after 100 earlier updates at this ρ
