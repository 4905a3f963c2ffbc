"""REINFORCE with a Gaussian policy (Eq. 2.2), its optimal baseline (§3.3.1, Peters & Schaal
2006), and importance-weighted REINFORCE with trajectory weights (§4.3.2, Meuleau et al. 2001).

The policy is π(a|s; M, σ) = N(a; Mᵀφ(s), diag σ²). Shapes (``docs/DESIGN.md``): actions
``[*B, N, T, k]``, features ``[*B, N, T, ℓ]``, returns ``[*B, N]``, M ``[*B, ℓ, k]``, σ ``[*B, k]``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from pgpe_rl.estimators._checks import check_finite, check_per_sample, check_returns
from pgpe_rl.estimators.baselines import advantage_coefficients, optimal_constant_baseline
from pgpe_rl.estimators.scores import policy_log_prob, policy_mean

__all__ = [
    "PolicyGradient",
    "trajectory_scores",
    "reinforce_gradient",
    "reinforce_optimal_baseline",
    "trajectory_log_weights",
]


class PolicyGradient(NamedTuple):
    """∇θĴ of the Gaussian policy split into its blocks: ``mu [*B, ℓ, k]``, ``sigma [*B, k]``."""

    mu: torch.Tensor
    sigma: torch.Tensor

    def norm(self) -> torch.Tensor:
        """‖∇θĴ‖ over both blocks, per trial: ``[*B]``."""
        return torch.sqrt(self.mu.square().sum((-1, -2)) + self.sigma.square().sum(-1))


def _validate(action, features, mu, sigma, returns=None) -> int:
    if mu.ndim < 2 or sigma.shape != (*mu.shape[:-2], mu.shape[-1]):
        raise ValueError(
            f"mu must have shape [*B, ℓ, k] and sigma [*B, k]; got mu {tuple(mu.shape)}, "
            f"sigma {tuple(sigma.shape)}"
        )
    batch, (ell, k) = mu.shape[:-2], mu.shape[-2:]
    if features.ndim != mu.ndim + 1 or features.shape[:-3] != batch or features.shape[-1] != ell:
        raise ValueError(
            f"features must have shape [*B, N, T, ℓ] = [{', '.join(map(str, batch))}"
            f"{', ' if batch else ''}N, T, {ell}]; got {tuple(features.shape)}"
        )
    if action.shape != (*features.shape[:-1], k):
        raise ValueError(
            f"action must have shape [*B, N, T, k] = {[*features.shape[:-1], k]}; "
            f"got {tuple(action.shape)}"
        )
    if not bool((sigma > 0).all()):
        raise ValueError(f"sigma must be > 0 everywhere; got min {sigma.min().item()!r}")
    for name, x in (("action", action), ("features", features), ("mu", mu), ("sigma", sigma)):
        check_finite(name, x)
    n = features.shape[-3]
    if returns is not None:
        check_returns(returns, batch, n)
    return n


def trajectory_scores(
    action: torch.Tensor, features: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Σₜ ∇θ log π(aₜ|sₜ, θ) per trajectory (the eligibility of Eq. 2.2).

    Returns:
        ``(score_mu [*B, N, ℓ, k], score_sigma [*B, N, k])``: Σₜ φ(sₜ) ((aₜ − Mᵀφ(sₜ))/σ²)ᵀ and
        Σₜ ((aₜ − Mᵀφ(sₜ))² − σ²)/σ³, the sums over t of
        :func:`~pgpe_rl.estimators.scores.policy_score`.

    The sum over t of the outer products is one matmul Φᵀ(resid/σ²) per trajectory, so the
    per-step scores ``[*B, N, T, ℓ, k]`` are never formed: with all previous data reused
    (IW-REINFORCE-OB, 9-DoF reaching: 10 trials × 1200 records × T = 100 × 18 × 9) they would
    take 1.5 GB and most of an update's time.
    """
    sigma = sigma.unsqueeze(-2).unsqueeze(-2)  # [*B, 1, 1, k]
    sigma2 = sigma.square()
    resid = action - policy_mean(features, mu)  # [*B, N, T, k]
    s_mu = features.transpose(-1, -2) @ (resid / sigma2)  # [*B, N, ℓ, k]
    s_sigma = ((resid.square() - sigma2) / (sigma2 * sigma)).sum(-2)
    return s_mu, s_sigma


def reinforce_gradient(
    action: torch.Tensor,
    features: torch.Tensor,
    mu: torch.Tensor,
    sigma: torch.Tensor,
    returns: torch.Tensor,
    baseline: float | torch.Tensor = 0.0,
    log_weights: torch.Tensor | None = None,
) -> PolicyGradient:
    """REINFORCE (Eq. 2.2) with a baseline (§3.3.1) and trajectory importance weights (§4.3.2).

    ∇θĴ = 1/N Σₙ wₙ (R(hⁿ) − b) Σₜ ∇θ log π(aₜⁿ|sₜⁿ, θ).

    Args:
        action, features, mu, sigma: see the module docstring.
        returns: ``[*B, N]``.
        baseline: a float, ``[*B]`` or ``[*B, N]``.
        log_weights: ``[*B, N]`` trajectory log-weights (:func:`trajectory_log_weights`) or
            ``None`` (w ≡ 1).

    Returns:
        :class:`PolicyGradient`.
    """
    n = _validate(action, features, mu, sigma, returns)
    if log_weights is not None:
        check_per_sample("log_weights", log_weights, mu.shape[:-2], n)
    if isinstance(baseline, torch.Tensor) and baseline.ndim > returns.ndim:
        raise ValueError(f"a REINFORCE baseline must be a float, [*B] or [*B, N]; got {tuple(baseline.shape)}")
    g_mu, g_sigma = trajectory_scores(action, features, mu, sigma)
    c, _ = advantage_coefficients(returns, baseline, log_weights)  # [*B, N, 1]
    return PolicyGradient((c[..., None] * g_mu).mean(-3), (c * g_sigma).mean(-2))


def reinforce_optimal_baseline(
    action: torch.Tensor,
    features: torch.Tensor,
    mu: torch.Tensor,
    sigma: torch.Tensor,
    returns: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    leave_one_out: bool = False,
) -> torch.Tensor:
    """The optimal constant baseline for REINFORCE (§3.3.1, Peters & Schaal 2006).

    b* = Σₙ wₙ² Rₙ ‖Σₜ ∇θ log π(aₜ|sₜ)‖² / Σₙ wₙ² ‖Σₜ ∇θ log π(aₜ|sₜ)‖², θ = (M, σ), the
    sample version of E[R ‖Σₜ ∇θ log π‖²] / E[‖Σₜ ∇θ log π‖²] (w ≡ 1 on-policy; with trajectory
    weights for IW-REINFORCE-OB, by the argument of Thm 4.2). Log space as for PGPE.

    Returns:
        ``[*B]``, or ``[*B, N]`` with ``leave_one_out=True``.
    """
    _validate(action, features, mu, sigma, returns)
    g_mu, g_sigma = trajectory_scores(action, features, mu, sigma)
    q = g_mu.square().sum((-1, -2)) + g_sigma.square().sum(-1)
    return optimal_constant_baseline(returns, q, log_weights, leave_one_out)


def trajectory_log_weights(
    action: torch.Tensor,
    features: torch.Tensor,
    mu: torch.Tensor,
    sigma: torch.Tensor,
    sample_log_prob: torch.Tensor,
) -> torch.Tensor:
    """Trajectory importance log-weights for off-policy REINFORCE (§4.3.2).

    log w(h) = Σₜ log π(aₜ|sₜ; θ) − Σₜ log π(aₜ|sₜ; θ′): the transition densities cancel, so
    the weight is the product of per-step policy ratios.

    Args:
        sample_log_prob: Σₜ log π(aₜ|sₜ; θ′) recorded at collection, ``[*B, N]``, computed with
            :func:`pgpe_rl.estimators.scores.policy_log_prob` so that θ′ = θ gives 0 exactly.

    Returns:
        ``[*B, N]``.
    """
    n = _validate(action, features, mu, sigma)
    check_per_sample("sample_log_prob", sample_log_prob, mu.shape[:-2], n)
    check_finite("sample_log_prob", sample_log_prob)
    return policy_log_prob(action, features, mu, sigma).sum(-1) - sample_log_prob
