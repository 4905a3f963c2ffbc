# Collection on this machine. workers: 1 collects in the training process (the default);
# workers: K > 1 runs K worker processes through TorchRL's ParallelEnv, each collecting a
# contiguous part of every iteration's episodes. The bits of a run depend on `shards` (null =
# workers), never on `workers`: see docs/scaling_out.md.
backend: local
workers: 1
shards: null
retries: 1
