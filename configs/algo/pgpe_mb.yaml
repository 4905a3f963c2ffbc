# PGPE with the moving-average baseline (§3.3.1). xi: the thesis gives none (see AlgoConfig).
name: PGPE-MB
family: pgpe
baseline: moving
weighting: none
window: 1
