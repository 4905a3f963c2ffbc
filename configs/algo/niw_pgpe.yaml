# NIW-PGPE (§4.2.1): reuse of all earlier samples without weights; inconsistent on purpose.
name: NIW-PGPE
family: pgpe
baseline: none
weighting: naive
window: null
