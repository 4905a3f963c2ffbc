# A SLURM cluster through Hydra's submitit launcher (pip install 'pgpe_rl[launchers]'): one SLURM
# job per run of a sweep, submitted as a job array. Our defaults over `submitit_slurm`:
#
#   pgpe-train -m hydra/launcher=slurm hydra.launcher.partition=<partition> seed=0,1,2,3,4
#
# Any key of the plugin's SlurmQueueConf can be overridden the same way (hydra.launcher.<key>=...),
# e.g. hydra.launcher.account=..., hydra.launcher.qos=..., hydra.launcher.setup='[module load x]'.
# tests/training/test_launchers.py runs this config through the plugin's SLURM launcher with
# submitit's local executor in place of sbatch (every slurm_* parameter is checked by name).
defaults:
  - submitit_slurm

partition: null          # the cluster's default partition unless set
timeout_min: 240         # one run of the thesis' experiments takes minutes; the humanoid longer
nodes: 1
tasks_per_node: 1        # one training process per job
cpus_per_task: 2         # ≥ collector.workers + 1 (the workers and the training process)
mem_gb: 8
gpus_per_node: null      # CPU only
array_parallelism: 64    # at most this many runs of the sweep at once
# No automatic resubmission on timeout: a resubmitted job would start its run afresh. Continue a
# run with `pgpe-train resume=<its run directory>` instead (checkpoints every iteration).
max_num_timeout: 0
