# @package _global_
# Shared by the primary configs of the experiment recipes (recipes/<id>.py): each lists
# `- _recipe` in its defaults. Not a training overlay (those carry `# @package _global_`).
quick: false   # true: a seconds-long smoke version of the experiment
seed: 0
out_dir: null  # null: Hydra's output directory
hydra:
  run:
    dir: outputs/${hydra:job.config_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
