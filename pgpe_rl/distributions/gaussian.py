"""The Gaussian hyper-policy p(θ|ρ) of PGPE (§2.3.3) as an ``nn.Module`` holding ρ = (η, τ)."""

from __future__ import annotations

import torch
from torch import nn

from pgpe_rl.estimators._checks import check_finite, check_hyper_params
from pgpe_rl.estimators.scores import hyper_log_prob, hyper_score
from pgpe_rl.estimators.updates import DEFAULT_TAU_FLOOR, bound_relative_change, clamp_tau

__all__ = ["GaussianHyperPolicy", "LinearGaussianPolicyParams"]


class GaussianHyperPolicy(nn.Module):
    """p(θ|ρ) = Πᵢ N(θᵢ; ηᵢ, τᵢ²), batched over independent trials.

    ``eta`` and ``tau`` are ``nn.Parameter`` of shape ``[*B, d]`` (``*B`` = trials, may be
    empty). τ is the standard deviation itself, as in the thesis (not its log): any optimizer
    may step it, and :meth:`clamp_tau_` applies the floor afterwards (§4.3.1).

    Args:
        eta: initial means ``[*B, d]``.
        tau: initial standard deviations: a float or a tensor broadcastable to ``eta``; > 0.
        tau_floor: the floor applied by :meth:`clamp_tau_` (0.05 in the thesis), a rule of the
            update: an initial τ below it is kept until the first :meth:`clamp_tau_` (a run's
            config refuses ``algo.explore.tau0 < algo.explore.tau_floor``).
    """

    def __init__(self, eta: torch.Tensor, tau: torch.Tensor | float = 1.0, tau_floor: float = DEFAULT_TAU_FLOOR):
        super().__init__()
        eta = torch.as_tensor(eta)
        if not eta.is_floating_point():
            eta = eta.to(torch.get_default_dtype())
        tau = torch.as_tensor(tau, dtype=eta.dtype, device=eta.device)
        try:
            tau = tau.expand_as(eta).clone()
        except RuntimeError:
            raise ValueError(f"tau must be a number or broadcast to eta's shape [*B, d] = {tuple(eta.shape)}; "
                             f"got tau of shape {tuple(tau.shape)}") from None
        check_hyper_params(eta, tau)
        if not tau_floor > 0:
            raise ValueError(f"tau_floor must be > 0; got {tau_floor!r}")
        self.eta = nn.Parameter(eta.clone())
        self.tau = nn.Parameter(tau)
        self.tau_floor = float(tau_floor)

    @property
    def dim(self) -> int:
        """d, the number of policy parameters."""
        return self.eta.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        """``*B``, the trial dims."""
        return self.eta.shape[:-1]

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """θₙ = η + τ zₙ, zₙ ~ N(0, I): ``[*B, n, d]`` (no gradient)."""
        if n < 1:
            raise ValueError(f"number of samples must be ≥ 1; got {n}")
        with torch.no_grad():
            z = torch.randn((*self.batch_shape, n, self.dim), generator=generator, dtype=self.eta.dtype, device=self.eta.device)
            return self.eta.unsqueeze(-2) + self.tau.unsqueeze(-2) * z

    def sample_symmetric(self, n_pairs: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Symmetric samples (§3.4.1): ``[*B, 2P, d]`` laid out as ``[θ⁺₁ … θ⁺_P, θ⁻₁ … θ⁻_P]``
        with θ±ₚ = η ± εₚ, εₚ ~ N(0, diag τ²)::

            index:   0 … P−1        P … 2P−1
            sample:  η + ε₁ … ε_P   η − ε₁ … ε_P
        """
        if n_pairs < 1:
            raise ValueError(f"number of pairs must be ≥ 1; got {n_pairs}")
        with torch.no_grad():
            z = torch.randn((*self.batch_shape, n_pairs, self.dim), generator=generator, dtype=self.eta.dtype, device=self.eta.device)
            eps = self.tau.unsqueeze(-2) * z
            eta = self.eta.unsqueeze(-2)
            return torch.cat([eta + eps, eta - eps], dim=-2)

    def log_prob(self, theta: torch.Tensor) -> torch.Tensor:
        """log p(θ|ρ): ``[*B, N, d] → [*B, N]`` (differentiable in ρ)."""
        return hyper_log_prob(theta, self.eta, self.tau)

    def score(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Closed-form (∇η log p, ∇τ log p), each ``[*B, N, d]`` (§2.3.3)."""
        return hyper_score(theta, self.eta.detach(), self.tau.detach())

    @torch.no_grad()
    def clamp_tau_(self, previous: torch.Tensor | None = None, max_change: float | None = None) -> torch.Tensor:
        """Apply the τ floor in place (§4.3.1), after bounding the relative change from
        ``previous`` to ``max_change`` if both are given (:func:`bound_relative_change`).

        Returns:
            The number of coordinates raised to the floor, ``[*B]``.
        """
        tau = self.tau
        if previous is not None and max_change is not None:
            tau = bound_relative_change(tau, previous, max_change)
        tau, n = clamp_tau(tau, self.tau_floor)
        self.tau.copy_(tau)
        return n


class LinearGaussianPolicyParams(nn.Module):
    """The parameters θ = (M, σ) of the Gaussian policy of REINFORCE (§2.3.1):
    a ~ N(Mᵀφ(s), diag σ²), with ``mu`` ``[*B, ℓ, k]`` and ``sigma`` ``[*B, k]`` as parameters.

    σ is stepped directly; :meth:`clamp_sigma_` applies the floor (§3.4.1 footnote: a σ that
    would go negative is set to 0.05).
    """

    def __init__(self, mu: torch.Tensor, sigma: torch.Tensor | float = 1.0, sigma_floor: float = DEFAULT_TAU_FLOOR):
        super().__init__()
        mu = torch.as_tensor(mu)
        if not mu.is_floating_point():
            mu = mu.to(torch.get_default_dtype())
        if mu.ndim < 2:
            raise ValueError(f"mu must have shape [*B, ℓ, k]; got {tuple(mu.shape)}")
        sigma = torch.as_tensor(sigma, dtype=mu.dtype, device=mu.device).expand(*mu.shape[:-2], mu.shape[-1]).clone()
        check_finite("mu", mu)  # as GaussianHyperPolicy refuses a NaN η
        check_finite("sigma", sigma)
        if not bool((sigma > 0).all()):
            raise ValueError(f"sigma must be > 0; got min {sigma.min().item()!r}")
        if not sigma_floor > 0:
            raise ValueError(f"sigma_floor must be > 0; got {sigma_floor!r}")
        self.mu = nn.Parameter(mu.clone())
        self.sigma = nn.Parameter(sigma)
        self.sigma_floor = float(sigma_floor)

    @property
    def batch_shape(self) -> torch.Size:
        return self.mu.shape[:-2]

    @torch.no_grad()
    def clamp_sigma_(self) -> torch.Tensor:
        """Apply the σ floor in place; returns the number of clamped entries ``[*B]``."""
        sigma, n = clamp_tau(self.sigma, self.sigma_floor)
        self.sigma.copy_(sigma)
        return n
