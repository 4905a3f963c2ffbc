"""Mountain car of §4.3.2, with the dynamics resolved in ``../shared/EXPERIMENTS.md``.

State s = (x, ẋ) on the landscape sin(3x); action a: the force. With mass w = 0.2 kg, friction
k = 0.3 and Δt = 0.1 s,

    ẋ_{t+1} = clip(ẋ_t + (−9.8 w cos(3x_t) + a_t/w − k ẋ_t) Δt, −1.5, 1.5),   (velocity first)
    x_{t+1} = clip(x_t + ẋ_{t+1} Δt, −1.2, 0.5),  ẋ_{t+1} ← 0 where the car hits the left wall,

r(s_t, a_t, s_{t+1}) = +1 if x_{t+1} ≥ 0.45 else −1; the episode does not end at the goal.
"""

from __future__ import annotations

import math

import torch
from torchrl.data import Bounded, TensorSpec

from pgpe_rl.envs.base import BatchedTaskEnv

__all__ = ["MountainCarEnv", "VALLEY_BOTTOM"]

#: The valley bottom of sin(3x) in [−1.2, 0.5]: 3x = −π/2.
VALLEY_BOTTOM = -math.pi / 6.0


class MountainCarEnv(BatchedTaskEnv):
    """Batched mountain car (§4.3.2); observation (x, ẋ) ``[N, 2]``, action (force) ``[N, 1]``.

    **Force bound** (the thesis gives none, only that "the force of the car is not strong enough
    to climb up the slope to directly reach the goal"): the applied force is clip(a, −0.3, 0.3).
    The action spec is ``Bounded(−0.3, 0.3)``; a policy's larger actions are clipped inside the
    step and recorded unclipped. With 0.3 a constant force from rest never reaches x ≥ 0.45 within
    T = 40 (whatever its sign), while a swing does (``tests/envs/test_mountain_car.py``); direct
    climbing becomes possible near 0.309, and at 0.2 the goal is reached only at step 36 by the
    best swing and almost never by θ ~ N(0, I) (``../shared/EXPERIMENTS.md``).

    Deterministic: the start is the valley bottom x₁ = −π/6 with ẋ₁ = 0; no generator draws.

    Args:
        num_envs: number of parallel episodes N.
        force_bound: clip of |a| (0.3).
        mass: w = 0.2 kg. friction: k = 0.3. gravity: 9.8. dt: Δt = 0.1 s.
        goal: the reward threshold 0.45.
        dtype, device, seed: see :class:`~pgpe_rl.envs.base.BatchedTaskEnv`.
    """

    observation_dim = 2
    action_dim = 1
    position_bounds = (-1.2, 0.5)
    velocity_bounds = (-1.5, 1.5)

    #: no random start, no noise: an episode is a function of the actions alone (the train loop
    #: runs the mean policy's test episode once per trial)
    deterministic = True

    def __init__(
        self,
        num_envs: int,
        *,
        force_bound: float = 0.3,
        mass: float = 0.2,
        friction: float = 0.3,
        gravity: float = 9.8,
        dt: float = 0.1,
        goal: float = 0.45,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
        seed: int | None = None,
    ) -> None:
        if not force_bound > 0:
            raise ValueError(f"force_bound must be > 0; got {force_bound}")
        self.force_bound = float(force_bound)
        self.mass = float(mass)
        self.friction = float(friction)
        self.gravity = float(gravity)
        self.dt = float(dt)
        self.goal = float(goal)
        super().__init__(num_envs, dtype=dtype, device=device, seed=seed)

    def _make_observation_spec(self, n: int) -> TensorSpec:
        low = torch.tensor([self.position_bounds[0], self.velocity_bounds[0]], dtype=self.dtype)
        high = torch.tensor([self.position_bounds[1], self.velocity_bounds[1]], dtype=self.dtype)
        return Bounded(
            low=low.expand(n, 2), high=high.expand(n, 2), shape=(n, 2), dtype=self.dtype,
            device=self.device,
        )

    def _make_action_spec(self, n: int) -> TensorSpec:
        return Bounded(
            low=-self.force_bound, high=self.force_bound, shape=(n, 1), dtype=self.dtype,
            device=self.device,
        )

    def _initial_state(self, n: int) -> torch.Tensor:
        state = torch.zeros((n, 2), dtype=self.dtype, device=self.device)
        state[:, 0] = VALLEY_BOTTOM
        return state

    def _transition(
        self, state: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        x, v = state[:, 0], state[:, 1]
        force = action[:, 0].clamp(-self.force_bound, self.force_bound)
        accel = -self.gravity * self.mass * torch.cos(3.0 * x) + force / self.mass
        v = (v + (accel - self.friction * v) * self.dt).clamp(*self.velocity_bounds)
        x = (x + v * self.dt).clamp(*self.position_bounds)
        v = torch.where((x <= self.position_bounds[0]) & (v < 0), torch.zeros_like(v), v)
        reward = torch.where(x >= self.goal, 1.0, -1.0).to(self.dtype)
        return torch.stack([x, v], dim=-1), reward
