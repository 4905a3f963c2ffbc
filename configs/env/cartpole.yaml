# Cart-pole swing-up (§3.4.2), 20 Gaussian kernels. The thesis gives no step constant for it;
# 0.1 (its value for the other small tasks) is our choice.
name: cartpole
horizon: 40
gamma: 0.9
features: cartpole_kernels
default_lr: 0.1
