tensorboard: true
csv: true
progress: true
plot: true
