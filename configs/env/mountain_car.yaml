# Mountain car (§4.3.2), 12 Gaussian kernels, ε = 1/‖∇ρĴ‖. The force bound is not in the
# thesis: 0.3 is the measured value at which the car cannot climb from rest but a swing
# reaches the goal within T = 40 (EXPERIMENTS.md).
name: mountain_car
horizon: 40
gamma: 0.95
features: mountain_car_kernels
default_lr: 1.0
force_bound: 0.3
