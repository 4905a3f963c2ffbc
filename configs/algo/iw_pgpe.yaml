# IW-PGPE (§4.2.1): all earlier samples, importance-weighted.
name: IW-PGPE
family: pgpe
baseline: none
weighting: importance
window: null
