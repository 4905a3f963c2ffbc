"""Cart-pole swing-up of §3.4.2.

State s = (φ, φ̇): the pole's angle (φ = 0 upright, wrapped to [0, 2π)) and angular velocity.
Action a: the force on the cart. With α = 1/(W + w) (the printed "α = 1/W + w" is an erratum,
``../shared/EXPERIMENTS.md``), the physics at Δt = 0.01 s is

    φ̇_{t+1} = φ̇_t + (9.8 sin φ_t − α w l φ̇_t² sin(2φ_t)/2 + α cos(φ_t) a_t)
                     / (4l/3 − α w l cos² φ_t) · Δt,
    φ_{t+1}  = φ_t + φ̇_{t+1} Δt,

and one action is held for 0.1 s, i.e. 10 physics substeps per decision step. The reward of a
decision step is cos φ at its end, r(s_t, a_t, s_{t+1}) = cos φ_{t+1}.
"""

from __future__ import annotations

import math

import torch

from pgpe_rl.envs.base import BatchedTaskEnv

__all__ = ["CartPoleSwingUpEnv", "wrap_angle"]

_TWO_PI = 2.0 * math.pi


def wrap_angle(phi: torch.Tensor) -> torch.Tensor:
    """φ mod 2π in [0, 2π), also in float32 (where ``remainder`` can round up to 2π itself)."""
    phi = torch.remainder(phi, _TWO_PI)
    return torch.where(phi >= _TWO_PI, phi - _TWO_PI, phi)


class CartPoleSwingUpEnv(BatchedTaskEnv):
    """Batched cart-pole swing-up (§3.4.2); observation (φ, φ̇) ``[N, 2]``, action ``[N, 1]``.

    Choices the thesis leaves open (documented departures):

    * **Initial state.** "Uniform": φ₁ ~ U[0, 2π) and φ̇₁ ~ U[−3π, 3π], the state space the thesis
      gives (φ ∈ [0, 2π], φ̇ ∈ [−3π, 3π]); ``init_angular_velocity`` sets the half-width 3π.
      Generator draws at reset: ``u = rand(N, 2)``, φ₁ = 2π u[:, 0], φ̇₁ = v (2 u[:, 1] − 1).
      No draws at steps (the dynamics are deterministic).
    * **Action bound.** None is given; by default the force is unbounded (``action_bound=None``).
      A float clips the force to [−bound, bound] inside the step (the recorded action is the
      policy's, unclipped).
    * **Angular velocity.** Not clipped: [−3π, 3π] is where the kernels lie, not a wall.
    * The angle is wrapped after every substep (cos and sin do not see the difference).

    Args:
        num_envs: number of parallel episodes N.
        cart_mass: W = 8 kg. pole_mass: w = 2 kg. pole_length: l = 0.5 m. gravity: 9.8.
        dt: physics step, 0.01 s. substeps: physics steps per action (0.1 s / 0.01 s = 10).
        init_angular_velocity: half-width of the uniform initial φ̇ (3π).
        action_bound: clip of |a|, or ``None``.
        dtype, device, seed: see :class:`~pgpe_rl.envs.base.BatchedTaskEnv`.
    """

    observation_dim = 2
    action_dim = 1

    def __init__(
        self,
        num_envs: int,
        *,
        cart_mass: float = 8.0,
        pole_mass: float = 2.0,
        pole_length: float = 0.5,
        gravity: float = 9.8,
        dt: float = 0.01,
        substeps: int = 10,
        init_angular_velocity: float = 3.0 * math.pi,
        action_bound: float | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
        seed: int | None = None,
    ) -> None:
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1; got {substeps}")
        if action_bound is not None and not action_bound > 0:
            raise ValueError(f"action_bound must be > 0 or None; got {action_bound}")
        self.cart_mass = float(cart_mass)
        self.pole_mass = float(pole_mass)
        self.pole_length = float(pole_length)
        self.gravity = float(gravity)
        self.dt = float(dt)
        # Not called frame_skip on purpose: torchrl would wrap the env in a FrameSkipTransform
        # (``../shared/TORCHRL_NOTES.md``).
        self.substeps = int(substeps)
        self.init_angular_velocity = float(init_angular_velocity)
        self.action_bound = None if action_bound is None else float(action_bound)
        self.alpha = 1.0 / (self.cart_mass + self.pole_mass)
        super().__init__(num_envs, dtype=dtype, device=device, seed=seed)

    def _initial_state(self, n: int) -> torch.Tensor:
        u = torch.rand((n, 2), generator=self._generator, dtype=self.dtype, device=self.device)
        phi = wrap_angle(_TWO_PI * u[:, :1])
        phi_dot = self.init_angular_velocity * (2.0 * u[:, 1:] - 1.0)
        return torch.cat([phi, phi_dot], dim=-1)

    def _transition(
        self, state: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.action_bound is not None:
            action = action.clamp(-self.action_bound, self.action_bound)
        a = action[:, 0]
        phi, phi_dot = state[:, 0], state[:, 1]
        aw_l = self.alpha * self.pole_mass * self.pole_length
        four_l_3 = 4.0 * self.pole_length / 3.0
        for _ in range(self.substeps):
            sin, cos = torch.sin(phi), torch.cos(phi)
            # sin(2φ)/2 = sin φ cos φ
            num = self.gravity * sin - aw_l * phi_dot.square() * sin * cos + self.alpha * cos * a
            phi_dot = phi_dot + num / (four_l_3 - aw_l * cos.square()) * self.dt
            phi = wrap_angle(phi + phi_dot * self.dt)
        return torch.stack([phi, phi_dot], dim=-1), torch.cos(phi)
