# TIW-eNAC (§4.3.2, §2.3.2): the episodic natural actor-critic on every stored record, each
# weighted by its trajectory importance weight truncated at 2 (Wawrzynski 2009); the natural
# gradient g and a constant come from the weighted regression of R on [Σₜ ∇ log π, 1], and
# θ ← θ + ε g/‖g‖ (ε = c/‖g‖, the thesis' rule). algo.explore.tau0 is the initial σ.
name: TIW-eNAC
family: reinforce
update_rule: natural
baseline: none   # eNAC fits its own constant baseline in the regression
weighting: importance
truncation: 2.0
window: null
