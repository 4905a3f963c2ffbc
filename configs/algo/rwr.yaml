# RWR (§2.3.4; Peters & Schaal 2007): the EM update of the Gaussian policy from the newest
# iteration's episodes, weighted by R − min R (the returns of mountain car are negative, the EM
# bound needs weights ≥ 0); σ² per step (the 1/T erratum). No learning rate.
name: RWR
family: reinforce
update_rule: em
baseline: none
weighting: none
window: 1
reward_transform: shift
