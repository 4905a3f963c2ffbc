# R³ (§4.3.2; Hachiya et al. 2011): reward-weighted regression (the EM update of §2.3.4) on every
# stored record, each weighted by (R − min R) times its trajectory importance weight wᵛ, ν = 1
# (the paper picks ν by importance-weighted cross-validation, not implemented). σ² per step
# (the 1/T erratum of §2.3.4). No learning rate: the update replaces (M, σ).
name: R3
family: reinforce
update_rule: em
baseline: none
weighting: importance
window: null
reward_transform: shift
iw_flatten: 1.0
