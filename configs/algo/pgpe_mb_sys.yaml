# PGPE-MB with symmetric sampling (§3.4.1, τ² erratum).
name: PGPE-MB-SyS
family: pgpe
baseline: moving
symmetric: true
weighting: none
window: 1
