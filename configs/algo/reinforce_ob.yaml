# REINFORCE with the optimal baseline of Peters & Schaal (§3.3.1).
name: REINFORCE-OB
family: reinforce
baseline: optimal
weighting: none
window: 1
