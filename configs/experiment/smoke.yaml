# @package _global_
# A seconds-long run of whatever algo/env is selected: `pgpe-train experiment=smoke`.
iterations: 5
trials: 2
eval_episodes: 10
