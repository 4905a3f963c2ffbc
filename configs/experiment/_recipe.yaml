# @package _global_
# Shared by the primary configs of the experiment recipes (recipes/<id>.py): each lists
# `- _recipe` in its defaults. Not a training overlay (those carry `# @package _global_`).
quick: false   # true: a seconds-long smoke version of the experiment
seed: 0
out_dir: null  # null: Hydra's output directory; a directory: the run's one directory (Hydra's .hydra/ too)
hydra:
  run:
    dir: outputs/${hydra:job.config_name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
    name: ${pgpe_rl_recipe_id:${hydra:job.config_name}}  # the log is <id>.log (Hydra's default name here was common.log)
  callbacks:
    # sizes, methods and quick overrides checked before Hydra makes a directory; out_dir=<dir> is the run directory
    recipe_first:
      _target_: pgpe_rl.experiments.common.RecipeFirst
