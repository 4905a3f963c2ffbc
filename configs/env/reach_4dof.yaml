# Upper-body humanoid reaching with 4 degrees of freedom (§4.3.3), MuJoCo; φ(s) = s, T = 100,
# γ = 0.9, ε = 0.1/‖∇ρĴ‖. Model, servo gains, control period and the control cost are our
# choices (documented in pgpe_rl/envs/assets/upper_body.xml and pgpe_rl/envs/humanoid.py).
name: reach_4dof
horizon: 100
gamma: 0.9
features: identity
default_lr: 0.1
