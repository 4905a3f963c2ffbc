tensorboard: true
csv: true
progress: true
plot: true
# A reach task's or an env=gym task's learned motion in TensorBoard (IMAGES tab,
# video/mean_policy): every 25th iteration and the last, one episode of trial 0's mean policy as a
# GIF (reach: 160x120 frames, T = 100: 51 frames, 10-30 kB, about 3 s of CPU rendering on a busy
# 2-core machine; env=gym: 160x160, at most ~100 frames, pgpe_rl.trainers.video); the other tasks
# ignore it. null: no videos.
video_every: 25
