# Any Gymnasium env with a continuous action space, through torchrl's GymEnv (a linear policy
# on the raw observation by default).
name: gym
gym_id: Pendulum-v1
horizon: 200
gamma: 0.99
features: identity
default_lr: 0.1
