# NIW-PGPE-OB: unweighted reuse with the optimal baseline.
name: NIW-PGPE-OB
family: pgpe
baseline: optimal
weighting: naive
window: null
