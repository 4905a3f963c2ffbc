# @package _global_
# (the file sets env.* and, beside it, the top-level eval_episodes and store.keep_trajectories)
# Any Gymnasium task with a continuous action space, e.g.
#   pgpe-train env=gym env.id=InvertedPendulum-v5 env.horizon=1000
# Episodes may end early (a fallen pendulum, a reached goal): each slot is retired at its end and
# the return sums the steps it took (docs/gym.md). a = clip(Θᵀ[s̃; 1]) with s̃ the observation,
# normalised per trial if env.normalize_obs=true.
env:
  name: gym
  id: InvertedPendulum-v5
  horizon: 1000
  gamma: 1.0
  features: identity_bias
  dtype: float64
  default_lr: 0.1
  # further keywords of gymnasium.make, added with Hydra's +: +env.kwargs.terminate_when_unhealthy=false
  kwargs: {}
  clip_actions: true
  normalize_obs: false
  # The search's start (algo.explore.tau0 / eta0_std null take these): η₀ = 0, as the peers start
  # at Θ = 0 with a small perturbation (ARS ν = 0.03); the thesis' τ₀ = 1, η₀ ~ N(0, I) saturates
  # the actions of a linear policy over ~18 features. τ₀ = 0.3 was chosen on tuning seeds 0-2 of
  # benchmarks/gym_suite.py's four tasks among 1, 0.3 and 0.1 (docs/gym.md); it is now the fallback
  # of the rule below (an unbounded action, policy.kind=mlp).
  default_tau0: 0.3
  default_eta0_std: 0.0
  # ... and τ₀ per coordinate = 0.5·h_j/√ℓ for the linear policy (h_j action j's half-range, ℓ the
  # features; at least algo.explore.tau_floor), so every action's perturbation spreads over half its
  # range on any task: 0.3 saturated the actions where ℓ is large (Ant-v5, ℓ = 106: its mean policy
  # fell from ~990 to ~0). Chosen in session 35 on seven Gymnasium tasks outside the suite (seeds
  # 200-201), after it tied 0.3 on the suite's tuning seeds (docs/gym.md). default_tau0 stays for an
  # action without bounds and for policy.kind=mlp; algo.explore.tau0 set overrides both.
  tau0_action_fraction: 0.5
  # algo.restart.ties_are_progress where null: a search that samples its best return again is not
  # restarted, so a solved task with a capped return (InvertedPendulum-v5's 1000) stays solved
  # (IW-PGPE-OB+'s restarts). On the 10 tuning seeds of benchmarks/gym_suite.py it changed only
  # InvertedPendulum's curves, at the same episodes to 950 (docs/gym.md); off on the thesis' tasks.
  default_ties_are_progress: true

# The evaluation: 10 test episodes per trial and evaluation, not config.yaml's 100 (the thesis'
# protocol for its own tasks). Each evaluation runs 2E episodes per trial (E draws θ ~ p(θ|ρ) and E
# of the mean policy), so at trials=10 episodes=10 E = 100 made 2000 test episodes against 100
# training ones: a default Hopper-v5 run spent ~45 s of each iteration evaluating (docs/gym.md).
# eval_episodes=100 on the command line restores it.
eval_episodes: 10

# The store keeps the records' θ, return, length and sampler, not each episode's trajectory: no
# loss reads it (the REINFORCE family's use the per-record statistics the store keeps), and padded
# to the horizon it made the store, and every checkpoint that holds it, grow with the history:
# Hopper-v5 at the defaults (IW-PGPE-OB, the whole history; trials=10 episodes=10) wrote
# checkpoints of 55 MB after 5 iterations (+11 MB per iteration, ~1.1 GB by iteration 100) against
# 0.47 MB, and Humanoid-v5 +300 MB per iteration; the same returns, bit for bit (session 44).
# store.keep_trajectories=true keeps them.
store:
  keep_trajectories: false
