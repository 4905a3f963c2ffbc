# PGPE-OB with symmetric sampling: the τ block's optimal baseline (§3.4.1).
name: PGPE-OB-SyS
family: pgpe
baseline: optimal
symmetric: true
weighting: none
window: 1
