# PGPE with the optimal constant baseline (Thm 3.4), estimated from the same samples.
name: PGPE-OB
family: pgpe
baseline: optimal
weighting: none
window: 1
