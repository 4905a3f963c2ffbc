# IW-PGPE-OB (Thm 4.2): the thesis' method; all earlier samples are reused (§4.3.2).
name: IW-PGPE-OB
family: pgpe
baseline: optimal
weighting: importance
window: null
