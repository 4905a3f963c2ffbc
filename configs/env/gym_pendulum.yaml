# @package _global_
# (the file sets env.* and, beside it, the top-level eval_episodes)
# Gymnasium's Pendulum-v1 (fixed 200-step episodes), a linear policy on the raw observation;
# configs/env/gym.yaml is the generic Gymnasium task (episodes that end early, a bias term).
env:
  name: gym
  id: Pendulum-v1
  horizon: 200
  gamma: 0.99
  features: identity
  default_lr: 0.1
  # as configs/env/gym.yaml: a search sampling its best return again (a return cap) is not restarted
  default_ties_are_progress: true

# The evaluation: 10 test episodes per trial (see configs/env/gym.yaml).
eval_episodes: 10
