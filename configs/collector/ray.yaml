# Collection by Ray actors (pip install 'pgpe_rl[ray]'), one per worker, on a local Ray instance
# (ray_address: null) or a running cluster (ray_address: auto, or ray://host:10001). Same shards,
# same bits as backend=local; see docs/scaling_out.md.
backend: ray
workers: 2
shards: null
retries: 1
ray_address: null
ray_cpus_per_worker: 1.0
