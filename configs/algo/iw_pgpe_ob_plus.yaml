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
# c = 0.5 with 8 steps: first chosen c = 1 with 4 steps on mountain car's tuning seeds; on 20
# tuning seeds of reach-2dof c = 0.5 with 8 steps reached the threshold on 75 % of the seeds
# (median 110 episodes) against 65 % (140), at a cost on mountain car within its noise
# (median 90 vs 80 episodes, success 97.5 % vs 95 %; benchmarks/ablation.py has both).
optim:
  kind: trust_region
  lr: 0.5
  # What importance weights allow and no on-policy PGPE can do: 8 steps per iteration on the
  # same window, each re-weighted at the ρ it starts from; τ changes by at most 20 % per iteration.
  updates_per_iteration: 8
  tau_max_change: 0.2
# On a plateau (every return used equal, so every gradient is exactly zero: mountain car before
# any episode reaches the goal) τ ← min(4τ, 8): the search widens instead of resampling as is.
# Only a plateau at the lowest return the trial has sampled: equal returns above it are a
# maximum the search climbed to (a return cap), which widening would throw it off.
explore:
  growth: 4.0
  tau_max: 8.0
# A trial whose search has not found a better sampled return for 5 iterations restarts from a
# fresh η ~ N(0, I) with τ ← max(τ, τ₀) (IPOP-CMA-ES's restarts, without the growing
# population); the best ended search is kept and the run ends on it where it scored strictly
# higher than the last search. On reach-2dof a quarter to a half of the searches converge to a local optimum
# (the hand ~8 cm from the target, τ near its floor after ~15 iterations); chosen on 20
# reach-2dof tuning seeds: P = 5 reached the threshold on 100 % (median 110 episodes) against
# 75 % without restarts; P = 3, 4, 6 and 8: 100, 100, 100 and 90 % (medians 195, 150, 110, 110).
restart:
  patience: 5
  fresh_eta: true
  keep_best: true
