"""Log-densities and closed-form score functions.

Two Gaussians appear in the thesis:

* the **hyper-policy** p(θ|ρ) of PGPE, ρ = (η, τ), diagonal (§2.3.3), whose score functions are
  ∇η log p = (θ − η)/τ² and ∇τ log p = ((θ − η)² − τ²)/τ³;
* the **Gaussian policy** π(a|s; μ, σ) = N(a; Mᵀφ(s), diag σ²) of REINFORCE (§2.3.1, Eq. 2.2),
  whose scores are ∇M log π = φ(s) ((a − Mᵀφ(s))/σ²)ᵀ and ∇σ log π = ((a − Mᵀφ(s))² − σ²)/σ³.

Shapes follow ``docs/DESIGN.md``: hyper-parameters ``[*B, d]``, samples ``[*B, N, d]``.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "hyper_log_prob",
    "hyper_log_prob_terms",
    "hyper_score",
    "policy_mean",
    "policy_log_prob",
    "policy_score",
]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def check_hyper_shapes(theta: torch.Tensor, eta: torch.Tensor, tau: torch.Tensor) -> None:
    """θ ``[*B', N, d]`` against ρ = (η ``[*B, d]``, τ ``[*B, d]``), ``*B'`` broadcastable against
    ``*B`` (one sample set against several ρ, as the mixture of samplers takes it). Shapes only:
    no pass over the data. Without it θ ``[N, d]`` against η ``[B, d]`` would broadcast to a
    ``[B, B]`` result of wrong values, without an error."""
    ok = eta.ndim >= 1 and tau.shape == eta.shape and theta.ndim == eta.ndim + 1 and theta.shape[-1] == eta.shape[-1]
    if ok:
        try:
            torch.broadcast_shapes(theta.shape[:-2], eta.shape[:-1])
        except RuntimeError:
            ok = False
    if not ok:
        batch = ", ".join(map(str, eta.shape[:-1]))
        raise ValueError(
            f"theta must have shape [*B, N, d] = [{batch}{', ' if batch else ''}N, {eta.shape[-1] if eta.ndim else '?'}] "
            f"for eta and tau of shape [*B, d]; got theta {tuple(theta.shape)}, eta {tuple(eta.shape)}, tau {tuple(tau.shape)}"
        )


def hyper_log_prob_terms(theta: torch.Tensor, eta: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """Per-coordinate terms log N(θᵢ; ηᵢ, τᵢ²) of the hyper-policy (§2.3.3): ``[*B, N, d]``.

    log p(θ|ρ) is their sum over the last dim, and the i-th term depends on (ηᵢ, τᵢ) only.
    Shapes are checked (:func:`check_hyper_shapes`), values are not.
    """
    check_hyper_shapes(theta, eta, tau)
    eta = eta.unsqueeze(-2)
    tau = tau.unsqueeze(-2)
    z = (theta - eta) / tau
    return -0.5 * z.square() - tau.log() - _LOG_SQRT_2PI


def hyper_log_prob(theta: torch.Tensor, eta: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """log p(θ|ρ) of the diagonal Gaussian hyper-policy (§2.3.3).

    Args:
        theta: samples ``[*B, N, d]``.
        eta: means ``[*B, d]``.
        tau: standard deviations ``[*B, d]``, positive.

    Returns:
        ``[*B, N]``: Σᵢ −(θᵢ − ηᵢ)²/(2τᵢ²) − log τᵢ − ½ log 2π.
    """
    return hyper_log_prob_terms(theta, eta, tau).sum(-1)


def hyper_score(
    theta: torch.Tensor, eta: torch.Tensor, tau: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form score functions of the hyper-policy (§2.3.3).

    Args:
        theta: samples ``[*B, N, d]``.
        eta: means ``[*B, d]``.
        tau: standard deviations ``[*B, d]``.

    Returns:
        ``(score_eta, score_tau)``, each ``[*B, N, d]``:
        ∇η log p = (θ − η)/τ², ∇τ log p = ((θ − η)² − τ²)/τ³.

    Shapes are checked as for :func:`hyper_log_prob_terms`.
    """
    check_hyper_shapes(theta, eta, tau)
    eta = eta.unsqueeze(-2)
    tau = tau.unsqueeze(-2)
    diff = theta - eta
    tau2 = tau.square()
    return diff / tau2, (diff.square() - tau2) / (tau2 * tau)


def policy_mean(features: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
    """Mean action Mᵀφ(s) of the Gaussian (or linear deterministic) policy.

    Args:
        features: φ(sₜ), ``[*B, N, T, ℓ]``.
        mu: mean parameters ``[*B, ℓ, k]``.

    Returns:
        ``[*B, N, T, k]``.
    """
    if mu.shape[-2:] == (1, 1):
        # ℓ = k = 1 (the toy task, a = θs): a 1×1 matmul is this single product, bit for bit,
        # and batched 1×1 matmuls cost ~20× it (0.5 ms per step at 10⁵ episodes).
        return features * mu.unsqueeze(-3)
    return features @ mu.unsqueeze(-3)


def policy_log_prob(
    action: torch.Tensor, features: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor
) -> torch.Tensor:
    """Per-step log π(aₜ|sₜ; M, σ) of the Gaussian policy (§2.3.1), summed over action dims.

    Args:
        action: ``[*B, N, T, k]``.
        features: ``[*B, N, T, ℓ]``.
        mu: ``[*B, ℓ, k]``.
        sigma: ``[*B, k]``, positive.

    Returns:
        ``[*B, N, T]``.
    """
    sigma = sigma.unsqueeze(-2).unsqueeze(-2)
    z = (action - policy_mean(features, mu)) / sigma
    return (-0.5 * z.square() - sigma.log() - _LOG_SQRT_2PI).sum(-1)


def policy_score(
    action: torch.Tensor, features: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form per-step scores of the Gaussian policy (§2.3.1, used in Eq. 2.2).

    Args:
        action: ``[*B, N, T, k]``.
        features: ``[*B, N, T, ℓ]``.
        mu: ``[*B, ℓ, k]``.
        sigma: ``[*B, k]``.

    Returns:
        ``(score_mu [*B, N, T, ℓ, k], score_sigma [*B, N, T, k])`` with
        ∇M log π = φ(s) ((a − Mᵀφ(s))/σ²)ᵀ and ∇σ log π = ((a − Mᵀφ(s))² − σ²)/σ³.
    """
    sigma = sigma.unsqueeze(-2).unsqueeze(-2)
    resid = action - policy_mean(features, mu)
    sigma2 = sigma.square()
    score_mu = features.unsqueeze(-1) * (resid / sigma2).unsqueeze(-2)
    score_sigma = (resid.square() - sigma2) / (sigma2 * sigma)
    return score_mu, score_sigma
