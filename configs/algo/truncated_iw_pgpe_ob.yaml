# Truncated IW-PGPE-OB (§4.3.3): w ← min{w, 2}, only the last 5 iterations reused.
name: Truncated-IW-PGPE-OB
family: pgpe
baseline: optimal
weighting: importance
truncation: 2.0
window: 5
