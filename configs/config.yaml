# The training system's root config. Groups: algo/ (the method: the estimator's options and its
# sections algo.optim, algo.explore, algo.restart), env/ (the task), logger/,
# collector/ (where episodes are collected: local processes or Ray; docs/scaling_out.md),
# experiment/ (smoke: a short run; the other files are the recipes' configs, python recipes/<id>.py). The schema (types, key names, choices) is
# pgpe_rl.config.TrainConfig; ranges are checked by pgpe_rl.config.validate, for every job of a
# run or sweep, before Hydra makes a directory (the callback below).
defaults:
  - train_schema
  - _self_
  - algo: iw_pgpe_ob
  - env: mountain_car
  - logger: default
  - collector: local
  - optional experiment: null   # last: an experiment overrides everything above

seed: 0
iterations: 100
episodes: 10          # N per iteration and trial
trials: 10            # independent runs, batched as tensors
eval_episodes: 100    # fresh test episodes per trial and evaluation (thesis: 100)
eval_every: 1
checkpoint_every: 1

store:                    # the replay store of the records (pgpe_rl.data.EpisodeStore)
  keep_trajectories: true # false: PGPE records without their trajectory (no loss reads it; 4x less memory at d=162, T=100)
  memmap_dir: null        # a directory: the records in memory-mapped files there (stores larger than memory)

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${algo.name}_${env.name}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}_${algo.name}_${env.name}
    subdir: ${hydra.job.num}_seed${seed}   # the job number first: a sweep over any key gets one directory per job
  job:
    chdir: false
  callbacks:
    # every job's config validated before Hydra writes anything; resume=<dir> continues in <dir>
    validate_first:
      _target_: pgpe_rl.train.ValidateFirst
