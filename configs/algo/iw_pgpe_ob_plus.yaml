# IW-PGPE-OB+ (docs/winning.md): the thesis' truncated IW-PGPE-OB at its core (importance weights
# w ← min{w, 2} on the records of the last 5 iterations, the optimal baseline of Thm 4.2), with
# what benchmarks/ablation.py showed it needs to beat evotorch's and MushroomRL's PGPE
# (benchmarks/peers.py). Chosen on tuning seeds (base seed 1) disjoint from the reported ones.
# Every option below the first block departs from the thesis (each is off by default):
name: IW-PGPE-OB+
family: pgpe
baseline: optimal
weighting: importance
truncation: 2.0
window: 5
# The thesis' normalised step measured in the Fisher metric of p(θ|ρ): every step moves p by
# KL = lr²/2, so its length in θ follows τ (long while exploring, short near the optimum) and one
# lr serves every task (the thesis needs c = 1 for mountain car, 0.1 for the humanoid).
optimizer: trust_region
lr: 1.0
# What importance weights allow and no on-policy PGPE can do: 4 steps per iteration on the same
# window, each re-weighted at the ρ it starts from; τ changes by at most 20 % per iteration.
updates_per_iteration: 4
tau_max_change: 0.2
# On a plateau (every return used equal, so every gradient is exactly zero: mountain car before
# any episode reaches the goal) τ ← min(4τ, 8): the search widens instead of resampling as is.
explore_growth: 4.0
explore_tau_max: 8.0
