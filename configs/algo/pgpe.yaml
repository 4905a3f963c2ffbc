# PGPE (Eq. 2.4): on-policy, no baseline.
name: PGPE
family: pgpe
baseline: none
weighting: none
window: 1
