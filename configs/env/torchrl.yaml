# @package _global_
# (the file sets env.* and, beside it, the top-level eval_episodes and store.keep_trajectories)
# Your own TorchRL env, e.g.
#   pgpe-train env=torchrl env.make=my_envs:make_env env.horizon=200
# env.make names 'module:function'; function(num_envs) (or function(num_envs, first_index=i), which
# collector.workers=K needs) returns a TorchRL EnvBase of batch [num_envs], one slot per episode,
# with a flat float "observation" and a continuous "action". Its episodes may end early (done per
# slot), as on env=gym (docs/gym.md): the same collection, policy a = clip(Θᵀ[s̃; 1]), normaliser
# and start. The module is imported by name (one beside the working directory is found too).
env:
  name: torchrl
  make: null
  horizon: 200
  gamma: 1.0
  features: identity_bias
  dtype: float64
  default_lr: 0.1
  # further keywords of the factory, added with Hydra's +: +env.kwargs.size=3
  kwargs: {}
  clip_actions: true
  normalize_obs: false
  # the start of env=gym (configs/env/gym.yaml): η₀ = 0, τ₀ = 0.5·h_j/√ℓ per coordinate of the
  # linear policy over bounded actions, 0.3 otherwise (TorchRL's Unbounded spec, or a bound at
  # ±finfo.max, is unbounded)
  default_tau0: 0.3
  default_eta0_std: 0.0
  tau0_action_fraction: 0.5
  # as configs/env/gym.yaml: a search sampling its best return again (a return cap) is not restarted
  default_ties_are_progress: true

# The evaluation: 10 test episodes per trial (see configs/env/gym.yaml).
eval_episodes: 10

# The store keeps the records' θ, return, length and sampler, not each episode's trajectory: no
# loss reads it (the REINFORCE family's use the per-record statistics the store keeps), and padded
# to the horizon it made the store, and every checkpoint that holds it, grow with the history:
# (as configs/env/gym.yaml) Hopper-v5 at the defaults (IW-PGPE-OB, the whole history; trials=10 episodes=10) wrote
# checkpoints of 55 MB after 5 iterations (+11 MB per iteration, ~1.1 GB by iteration 100) against
# 0.47 MB, and Humanoid-v5 +300 MB per iteration; the same returns, bit for bit (session 44).
# store.keep_trajectories=true keeps them.
store:
  keep_trajectories: false
