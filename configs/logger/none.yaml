# No sinks (tests, sweeps that only need the returned numbers); checkpoints still written.
tensorboard: false
csv: false
progress: false
plot: false
video_every: null
