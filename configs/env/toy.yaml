# The 1-D toy system of §3.4.1/§4.3.1: s' = s + a + ε, r = exp(−s²/2 − a²/2) + 1, a = θs.
name: toy
horizon: 10
gamma: 0.9
features: identity
default_lr: 0.1
