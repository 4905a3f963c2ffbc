# REINFORCE (Eq. 2.2) with the Gaussian policy; algo.explore.tau0 is the initial σ.
name: REINFORCE
family: reinforce
baseline: none
weighting: none
window: 1
