"""The thesis' update rule: ρ ← ρ + ε ∇ρĴ with ε = c/‖∇ρĴ‖ (Matsubara et al. 2010; §4.3.1),
and the floor on τ (§4.3.1: τ below 0.05 is set to 0.05; §3.4.1 footnote).

For use with torch.optim see :class:`pgpe_rl.optim.NormalizedGradientAscent` and
:meth:`pgpe_rl.distributions.GaussianHyperPolicy.clamp_tau_`.
"""

from __future__ import annotations

import torch

__all__ = ["DEFAULT_TAU_FLOOR", "normalized_step_size", "clamp_tau", "bound_relative_change", "adaptive_step"]

DEFAULT_TAU_FLOOR = 0.05


def normalized_step_size(grad_norm: torch.Tensor, c: float) -> torch.Tensor:
    """ε = c/‖∇ρĴ‖, and 0 where ‖∇ρĴ‖ = 0 (no step rather than 0/0 = NaN)."""
    if not c > 0:
        raise ValueError(f"step constant c must be > 0; got {c!r}")
    positive = grad_norm > 0
    return torch.where(positive, c / torch.where(positive, grad_norm, torch.ones_like(grad_norm)), torch.zeros_like(grad_norm))


def clamp_tau(tau: torch.Tensor, floor: float = DEFAULT_TAU_FLOOR) -> tuple[torch.Tensor, torch.Tensor]:
    """τ ← max(τ, floor) elementwise.

    Returns:
        ``(clamped τ, number of clamped coordinates per trial [*B])``.
    """
    if not floor > 0:
        raise ValueError(f"tau floor must be > 0; got {floor!r}")
    below = tau < floor
    return torch.where(below, torch.full_like(tau, floor), tau), below.sum(-1)


def bound_relative_change(new: torch.Tensor, old: torch.Tensor, max_change: float) -> torch.Tensor:
    """Keep each coordinate of ``new`` within old·(1 ± max_change): a bound on the relative change
    of τ per update (evotorch's ``stdev_max_change``, 0.2 by default there; not in the thesis).
    It stops one noisy τ-gradient from collapsing the exploration."""
    if not max_change > 0:
        raise ValueError(f"max_change must be > 0; got {max_change!r}")
    return torch.minimum(torch.maximum(new, old * (1.0 - max_change)), old * (1.0 + max_change))


def adaptive_step(
    eta: torch.Tensor,
    tau: torch.Tensor,
    grad_eta: torch.Tensor,
    grad_tau: torch.Tensor,
    c: float,
    tau_floor: float = DEFAULT_TAU_FLOOR,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One ascent step ρ ← ρ + (c/‖∇ρĴ‖) ∇ρĴ per trial, then the τ floor.

    ‖∇ρĴ‖ is the norm over all 2d coordinates of ρ of each trial. Where it is zero (e.g. all
    returns equal with a baseline) ρ is returned unchanged bit for bit.

    Args:
        eta, tau, grad_eta, grad_tau: ``[*B, d]``.
        c: the step length (c = 0.1 toy and humanoid, c = 1 mountain car in the thesis).
        tau_floor: τ below it is set to it.

    Returns:
        ``(eta, tau, n_clamped [*B])``.
    """
    norm = torch.sqrt(grad_eta.square().sum(-1) + grad_tau.square().sum(-1))
    if not bool(torch.isfinite(norm).all()):
        raise ValueError("the gradient is not finite; refusing to update rho")
    eps = normalized_step_size(norm, c)[..., None]
    moving = (norm > 0)[..., None]
    eta = torch.where(moving, eta + eps * grad_eta, eta)
    tau = torch.where(moving, tau + eps * grad_tau, tau)
    tau, clamped = clamp_tau(tau, tau_floor)
    return eta, tau, clamped
