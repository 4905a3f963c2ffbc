"""Feature maps φ(s) of the thesis' linear and Gaussian policies, as ``nn.Module``\\ s.

Each maps an observation ``[..., obs_dim]`` to features ``[..., out_features]`` in the
observation's dtype. They live with the envs (they encode each task's state space) and are
applied policy-side, on ``"observation"``.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn

__all__ = ["IdentityFeatures", "IdentityBiasFeatures", "CartPoleKernels", "MountainCarKernels"]


class IdentityFeatures(nn.Module):
    """φ(s) = s (the toy task, §3.4.1, a = θ s; the humanoid, φ(s) = s)."""

    def __init__(self, in_features: int) -> None:
        super().__init__()
        if in_features < 1:
            raise ValueError(f"in_features must be >= 1; got {in_features}")
        self.in_features = in_features
        self.out_features = in_features

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if observation.shape[-1] != self.in_features:
            raise ValueError(
                f"observation must end in {self.in_features}; got {tuple(observation.shape)}"
            )
        return observation


class IdentityBiasFeatures(nn.Module):
    """φ(s) = [s, 1]: a linear policy with a bias term, a = Θᵀ[s; 1] (ℓ = obs_dim + 1).

    Not in the thesis (its tasks are symmetric about s = 0 and use φ(s) = s or kernels); the
    usual linear policy of Gymnasium tasks (ARS, evotorch's linear policies). The bias is the last
    feature, so Θ's last row is the action offset.
    """

    def __init__(self, in_features: int) -> None:
        super().__init__()
        if in_features < 1:
            raise ValueError(f"in_features must be >= 1; got {in_features}")
        self.in_features = in_features
        self.out_features = in_features + 1

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if observation.shape[-1] != self.in_features:
            raise ValueError(
                f"observation must end in {self.in_features}; got {tuple(observation.shape)}"
            )
        ones = observation.new_ones((*observation.shape[:-1], 1))
        return torch.cat([observation, ones], dim=-1)


class CartPoleKernels(nn.Module):
    """The 20 Gaussian kernels of §3.4.2 on s = (φ, φ̇).

    φ_i(s) = exp(−[((cos φ − cos c_i)² + (sin φ − sin c_i)²)/4 + (φ̇ − ċ_i)²/(6π)²] / (2σ²)),
    σ = 0.5, centres (c_i, ċ_i) on {0, π/2, π, 3π/2} × {−3π, −3π/2, 0, 3π/2, 3π}, ordered
    angle-major: i = 5 · (index of c_i) + (index of ċ_i).
    """

    out_features = 20

    def __init__(self, sigma: float = 0.5) -> None:
        super().__init__()
        angles = [0.0, math.pi / 2, math.pi, 3 * math.pi / 2]
        velocities = [-3 * math.pi, -3 * math.pi / 2, 0.0, 3 * math.pi / 2, 3 * math.pi]
        centres = torch.tensor(list(itertools.product(angles, velocities)), dtype=torch.float64)
        self.sigma = float(sigma)
        self.register_buffer("centres", centres, persistent=False)
        self.register_buffer("cos_c", centres[:, 0].cos(), persistent=False)
        self.register_buffer("sin_c", centres[:, 0].sin(), persistent=False)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        phi = observation[..., 0:1]
        phi_dot = observation[..., 1:2]
        cos_c = self.cos_c.to(observation)
        sin_c = self.sin_c.to(observation)
        vel_c = self.centres[:, 1].to(observation)
        angular = ((phi.cos() - cos_c).square() + (phi.sin() - sin_c).square()) / 4.0
        velocity = (phi_dot - vel_c).square() / (6.0 * math.pi) ** 2
        return torch.exp(-(angular + velocity) / (2.0 * self.sigma**2))


class MountainCarKernels(nn.Module):
    """The 12 Gaussian kernels of §4.3.2 on s = (x, ẋ).

    φ_i(s) = exp(−‖s − c_i‖² / (2κ²)), κ = 1, centres on {−1.2, −0.35, 0.5} × {−1.5, −0.5, 0.5,
    1.5}, ordered position-major: i = 4 · (index of the position) + (index of the velocity).
    """

    out_features = 12

    def __init__(self, kappa: float = 1.0) -> None:
        super().__init__()
        centres = torch.tensor(
            list(itertools.product([-1.2, -0.35, 0.5], [-1.5, -0.5, 0.5, 1.5])),
            dtype=torch.float64,
        )
        self.kappa = float(kappa)
        self.register_buffer("centres", centres, persistent=False)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        diff = observation.unsqueeze(-2) - self.centres.to(observation)
        return torch.exp(-diff.square().sum(-1) / (2.0 * self.kappa**2))
