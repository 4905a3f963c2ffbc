"""Exact expected returns and true gradients of the toy task (§3.4.1), for the Chapter 3 recipes.

The toy system s' = s + a + ε, ε ~ N(0, ν²) (ν = 0.5), s₁ ~ N(0, 1), r = exp(−s²/2 − a²/2) + 1 is
linear-Gaussian under both policies of the chapter, so every state is a zero-mean Gaussian whose
variance vₜ follows a scalar recursion, and E[rₜ] has a closed form:

* linear policy a = θs (PGPE's lower level): v₁ = 1, vₜ₊₁ = (1 + θ)² vₜ + ν²,
  E[rₜ] = 1 + (1 + (1 + θ²) vₜ)^(−1/2);
* Gaussian policy a ~ N(μs, σ²) (REINFORCE): v₁ = 1, vₜ₊₁ = (1 + μ)² vₜ + σ² + ν²,
  E[rₜ] = 1 + (1 + σ²)^(−1/2) (1 + vₜ (1 + μ²/(1 + σ²)))^(−1/2)
  (first E over a given s, then over s ~ N(0, vₜ)).

E[R] = Σₜ γ^(t−1) E[rₜ]. PGPE's J(η, τ) = ∫ N(θ; η, τ²) E[R|θ] dθ is a one-dimensional integral,
done on a fixed fine θ grid (trapezoid; spacing well below the smallest τ, the floor 0.05), so
that the true gradients ∇ρJ and ∇(μ,σ)J come from autograd. The env's state clamp (|s| ≤ 100,
``pgpe_rl.envs.ToyEnv``) changes no reward, so these are the expectations of its returns too
(``tests/experiments/test_toy_exact.py`` checks both against Monte Carlo).

We use them where the thesis needs a "true" quantity: the bias reference of Table 3.1, the
contour of Fig. 3.3 and the final returns of Fig. 3.4 (no test-episode noise).
"""

from __future__ import annotations

import math

import torch

from pgpe_rl.estimators import PolicyGradient, RhoGradient

__all__ = [
    "toy_linear_expected_return",
    "toy_gaussian_expected_return",
    "toy_pgpe_expected_return",
    "toy_pgpe_true_gradient",
    "toy_reinforce_true_gradient",
]

NOISE_STD = 0.5
_GRID = (-40.0, 40.0, 0.004)  # θ grid of the J(η, τ) integral: [lo, hi], spacing


def _discounted_sum(mean_reward_of_variance, v1: torch.Tensor, a: torch.Tensor, b: torch.Tensor, horizon: int, gamma: float) -> torch.Tensor:
    v, total = v1, torch.zeros_like(v1)
    for t in range(horizon):  # T ≤ 50 scalar-recursion steps over whole tensors
        total = total + gamma**t * mean_reward_of_variance(v)
        v = a * v + b
    return total


def toy_linear_expected_return(theta: torch.Tensor, horizon: int, gamma: float, noise_std: float = NOISE_STD) -> torch.Tensor:
    """E[R(h) | θ] of the toy task with a = θs, elementwise over any shape of θ."""
    one = torch.ones_like(theta)
    return _discounted_sum(lambda v: 1.0 + torch.rsqrt(1.0 + (1.0 + theta.square()) * v), one, (1.0 + theta).square(), noise_std**2 * one, horizon, gamma)


def toy_gaussian_expected_return(mu: torch.Tensor, sigma: torch.Tensor, horizon: int, gamma: float, noise_std: float = NOISE_STD) -> torch.Tensor:
    """J(μ, σ) = E[R(h)] of the toy task under a ~ N(μs, σ²), elementwise (broadcast μ, σ)."""
    mu, sigma = torch.broadcast_tensors(mu, sigma)
    s2 = sigma.square()
    k = 1.0 + mu.square() / (1.0 + s2)
    scale = torch.rsqrt(1.0 + s2)
    return _discounted_sum(lambda v: 1.0 + scale * torch.rsqrt(1.0 + v * k), torch.ones_like(mu), (1.0 + mu).square(), s2 + noise_std**2, horizon, gamma)


def toy_pgpe_expected_return(eta: torch.Tensor, tau: torch.Tensor, horizon: int, gamma: float, noise_std: float = NOISE_STD) -> torch.Tensor:
    """J(η, τ) = E_{θ~N(η, τ²)} E[R|θ], elementwise over broadcast η, τ (differentiable).

    Trapezoid rule on θ ∈ [−40, 40] with spacing 0.004 (10 points per σ at the τ floor 0.05;
    the Gaussian's mass outside the grid is negligible for |η| + 8τ < 40)."""
    eta, tau = torch.broadcast_tensors(eta, tau)
    lo, hi, h = _GRID
    grid = torch.arange(lo, hi + h / 2, h, dtype=eta.dtype, device=eta.device)
    f = toy_linear_expected_return(grid, horizon, gamma, noise_std)  # [G]
    flat_eta, flat_tau = eta.reshape(-1, 1), tau.reshape(-1, 1)
    out = []
    for e, t in zip(flat_eta.split(256), flat_tau.split(256)):  # bounded memory: 256 × 20001
        z = (grid - e) / t
        dens = torch.exp(-0.5 * z.square()) / (t * math.sqrt(2.0 * math.pi))
        out.append(torch.trapezoid(dens * f, dx=h, dim=-1))
    return torch.cat(out).reshape(eta.shape)


def toy_pgpe_true_gradient(eta: torch.Tensor, tau: torch.Tensor, horizon: int, gamma: float) -> RhoGradient:
    """∇(η,τ) J of the toy task (d = 1), by autograd through :func:`toy_pgpe_expected_return`;
    blocks shaped like ``eta``/``tau`` (``[*B, 1]``)."""
    e = eta.detach().clone().requires_grad_(True)
    t = tau.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        ge, gt = torch.autograd.grad(toy_pgpe_expected_return(e, t, horizon, gamma).sum(), (e, t))
    return RhoGradient(ge, gt)


def toy_reinforce_true_gradient(mu: torch.Tensor, sigma: torch.Tensor, horizon: int, gamma: float) -> PolicyGradient:
    """∇(μ,σ) J of the toy task under the Gaussian policy; ``mu`` ``[*B, 1, 1]``, ``sigma``
    ``[*B, 1]`` as in ``docs/DESIGN.md``."""
    m = mu.detach().clone().requires_grad_(True)
    s = sigma.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        j = toy_gaussian_expected_return(m[..., 0, 0], s[..., 0], horizon, gamma)
        gm, gs = torch.autograd.grad(j.sum(), (m, s))
    return PolicyGradient(gm, gs)
