# Any Gymnasium task with a continuous action space, e.g.
#   pgpe-train env=gym env.id=InvertedPendulum-v5 env.horizon=1000
# Episodes may end early (a fallen pendulum, a reached goal): each slot is retired at its end and
# the return sums the steps it took (docs/gym.md). a = clip(Θᵀ[s̃; 1]) with s̃ the observation,
# normalised per trial if env.normalize_obs=true.
name: gym
id: InvertedPendulum-v5
horizon: 1000
gamma: 1.0
features: identity_bias
dtype: float64
default_lr: 0.1
clip_actions: true
normalize_obs: false
