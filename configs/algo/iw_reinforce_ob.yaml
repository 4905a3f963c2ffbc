# IW-REINFORCE-OB (§4.3.2): trajectory importance weights and the optimal baseline.
name: IW-REINFORCE-OB
family: reinforce
baseline: optimal
weighting: importance
window: null
