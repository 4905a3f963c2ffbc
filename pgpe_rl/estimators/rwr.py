"""Reward-weighted regression (RWR, §2.3.4; Peters & Schaal 2007), the EM update of the Gaussian
policy π(a|s; M, σ) = N(a; Mᵀφ(s), diag σ²), and its sample-reuse version R³ (§4.3.2;
Hachiya et al. 2011).

**The update** (the sample formulas of §2.3.4, for k action dims, with episode weights uₙ ≥ 0):

    M̂ = (Σₙ uₙ Σₜ φ(sₜⁿ) φ(sₜⁿ)ᵀ)⁻¹ Σₙ uₙ Σₜ φ(sₜⁿ) aₜⁿᵀ,
    σ̂ⱼ² = Σₙ uₙ Σₜ (aₜⱼⁿ − M̂ⱼᵀ φ(sₜⁿ))² / (T Σₙ uₙ).

M̂ is the weighted least-squares fit of the actions on the features, every step of episode n
weighted by uₙ. It is the maximiser of the EM lower bound Q(θ) ∝ Σₙ uₙ Σₜ log π(aₜⁿ|sₜⁿ; θ).

**Erratum (σ).** The thesis prints σ̂² = (Σ R)⁻¹ Σₙ Rₙ Σₜ (aₜ − μ̂ᵀφ)², without the 1/T. Setting
∂Q/∂σ = Σₙ uₙ Σₜ ((aₜ − μᵀφ)²/σ³ − 1/σ) = 0 gives the division by T Σₙ uₙ: the printed form is
T times the maximiser (σ would grow by √T = 6.3 per update on mountain car). We divide by T
(``sigma_per_step=True``); ``False`` gives the printed formula.

**Weights.** §2.3.4 weights episodes by R(h), which makes the EM bound valid only for R ≥ 0. The
mountain car's returns are all negative (r = ±1, the floor is −17.43), so the returns are mapped
to non-negative weights first (:func:`rwr_return_log_weights`, a choice the thesis leaves open):

* ``"shift"`` (default): uₙ = Rₙ − minₘ Rₘ — the printed linear weighting, shifted so that the
  worst record of the set gets weight 0;
* ``"exp"``: uₙ = exp(β (Rₙ − maxₘ Rₘ)/(maxₘ Rₘ − minₘ Rₘ)) — the exponential transformation of
  Peters & Schaal (2007), with the temperature scaled to the range of the returns;
* ``"none"``: uₙ = Rₙ (the printed formula; refuses negative returns).

Where every weight is 0 (all returns equal under ``"shift"``) :func:`rwr_update` falls back to
equal weights: the maximum-likelihood refit of the data. The updater
(:class:`pgpe_rl.objectives.RewardWeightedRegression`) does not update a trial whose returns are
all equal at all: the returns then carry no information, and the refit would only add sampling
noise (as the gradient methods, whose gradient is then exactly 0; ``../shared/RELIABILITY.md``).

**R³.** With sample reuse the EM bound at the current θ is estimated from records drawn by
earlier policies θ′: Q(θ) ∝ Σₙ wₙ uₙ Σₜ log π(aₜⁿ|sₜⁿ; θ), with the trajectory importance weight
wₙ = Πₜ π(aₜⁿ|sₜⁿ; θ)/π(aₜⁿ|sₜⁿ; θ′) (the transition densities cancel). Hachiya et al. (2011) also
flatten the weights, wᵛ with ν ∈ [0, 1] chosen by importance-weighted cross-validation; ν is a
fixed parameter here (ν = 1: plain importance weighting). All weights stay in log space:
log(wᵛ u) = ν log w + log u.

**Singular systems.** Σₙ uₙ Σₜ φφᵀ is singular when the weight sits on few episodes whose states
do not span the features (the 12 wide kernels of mountain car are nearly collinear along one
trajectory). As for eNAC, a relative ridge λ (tr A/ℓ) I is added (λ = 1e-6 by default).

**Episodes that end early** (``env=gym``): :func:`statistics_rwr_update` regresses the steps each
episode took from its trajectory statistics, and divides σ̂²'s sum by Σₙ sₙ Lₙ instead of T.
"""

from __future__ import annotations

from typing import Literal

import torch

from pgpe_rl.estimators._checks import check_finite, check_log_weights
from pgpe_rl.estimators.nac import DEFAULT_RIDGE, _normalized_weights
from pgpe_rl.estimators.reinforce import check_statistics_finite, check_statistics_shapes

__all__ = ["RewardTransform", "rwr_return_log_weights", "rwr_update", "statistics_rwr_update"]

RewardTransform = Literal["shift", "exp", "none"]


def rwr_return_log_weights(
    returns: torch.Tensor, transform: RewardTransform = "shift", beta: float = 10.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """log uₙ, the non-negative reward weights of RWR (§2.3.4) from the returns (see the module
    docstring for the transforms and why).

    Args:
        returns: ``[*B, N]`` (every record whose actions are regressed, reused ones included).
        transform: ``"shift"``, ``"exp"`` or ``"none"``.
        beta: β of ``"exp"`` (> 0), in units of the range of the returns.

    Returns:
        ``(log u [*B, N] (−inf for zero weights), reference [*B])`` where the reference is the
        return mapped to the largest weight's scale: min R (``"shift"``), max R (``"exp"``), 0.
    """
    if returns.ndim < 1 or returns.shape[-1] == 0:
        raise ValueError(f"returns must have shape [*B, N] with N ≥ 1; got {tuple(returns.shape)}")
    check_finite("returns", returns)
    if transform == "shift":
        lo = returns.amin(-1)
        return (returns - lo[..., None]).log(), lo
    if transform == "exp":
        if not beta > 0:
            raise ValueError(f"beta must be > 0; got {beta!r}")
        hi, lo = returns.amax(-1), returns.amin(-1)
        span = hi - lo
        safe = torch.where(span > 0, span, torch.ones_like(span))
        return beta * (returns - hi[..., None]) / safe[..., None], hi
    if transform == "none":
        if bool((returns < 0).any()):
            raise ValueError(
                f"reward weighting without a transform needs returns ≥ 0 (the EM bound of §2.3.4); got min "
                f"{returns.min().item()!r}; use transform='shift' or 'exp'"
            )
        return returns.log(), torch.zeros(returns.shape[:-1], dtype=returns.dtype, device=returns.device)
    raise ValueError(f"transform must be 'shift', 'exp' or 'none'; got {transform!r}")


def rwr_update(
    action: torch.Tensor,
    features: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    ridge: float = DEFAULT_RIDGE,
    sigma_per_step: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The RWR / R³ M-step (§2.3.4): the weighted maximum-likelihood Gaussian policy.

    M̂ = (Σₙ uₙ Σₜ φφᵀ + λ')⁻¹ Σₙ uₙ Σₜ φ aᵀ and σ̂ⱼ² = Σₙ uₙ Σₜ (aₜⱼ − M̂ⱼᵀφ)² / (T Σ uₙ),
    λ' = λ tr(Σₙ uₙ Σₜ φφᵀ)/ℓ. Only relative weights matter (they are normalised first).

    Args:
        action: ``[*B, N, T, k]``.
        features: ``[*B, N, T, ℓ]``.
        log_weights: log of the episode weights uₙ (times wₙᵛ for R³), ``[*B, N]``, −inf for
            excluded records; ``None`` for equal weights.
        ridge: λ ≥ 0 (0: no ridge; a singular system then falls back to the pseudo-inverse).
        sigma_per_step: divide the σ² sum by T (the EM maximiser); ``False``: the printed
            formula of §2.3.4 (see the erratum in the module docstring).

    Returns:
        ``(mu [*B, ℓ, k], sigma [*B, k])``. σ may be 0 (actions fitted exactly); the caller
        applies its floor.
    """
    if features.ndim < 3 or action.shape[:-1] != features.shape[:-1]:
        raise ValueError(
            f"features must have shape [*B, N, T, ℓ] and action [*B, N, T, k]; got {tuple(features.shape)} and "
            f"{tuple(action.shape)}"
        )
    n, t_len, ell = features.shape[-3:]
    if n == 0:
        raise ValueError("no records (N = 0)")
    if not ridge >= 0:
        raise ValueError(f"ridge must be ≥ 0; got {ridge!r}")
    if log_weights is not None:
        check_log_weights(log_weights, features.shape[:-3], n)
    s = _normalized_weights(log_weights, features[..., 0, 0])  # [*B, N]
    sf = s[..., None, None] * features  # [*B, N, T, ℓ]
    gram = torch.einsum("...ntl,...ntm->...lm", sf, features)  # [*B, ℓ, ℓ]
    cross = torch.einsum("...ntl,...ntk->...lk", sf, action)  # [*B, ℓ, k]
    if not (bool(torch.isfinite(gram).all()) and bool(torch.isfinite(cross).all())):
        # a NaN or inf in the inputs reaches these sums: name the input before a solver fails on it
        # (eigh of an inf system does not converge); only then are the inputs read a second time
        check_finite("features", features)
        check_finite("action", action)
    mu = _m_step_mean(gram, cross, ridge)
    resid = action - features @ mu.unsqueeze(-3)  # [*B, N, T, k]
    var = (s[..., None] * resid.square().sum(-2)).sum(-2)  # Σₙ sₙ Σₜ (a − M̂ᵀφ)², [*B, k]
    if sigma_per_step:
        var = var / t_len
    return mu, var.sqrt()


def _m_step_mean(gram: torch.Tensor, cross: torch.Tensor, ridge: float) -> torch.Tensor:
    """M̂ = (Σₙ sₙ Σₜ φφᵀ + λ')⁻¹ Σₙ sₙ Σₜ φaᵀ with the relative ridge λ' = λ tr(·)/ℓ, from the
    weighted sums ``gram`` ``[*B, ℓ, ℓ]`` and ``cross`` ``[*B, ℓ, k]``; M̂ = 0 where the Gram is 0."""
    ell = gram.shape[-1]
    scale = torch.diagonal(gram, dim1=-2, dim2=-1).sum(-1) / ell
    live = scale > 0
    lam = ridge * torch.where(live, scale, torch.ones_like(scale))
    eye = torch.eye(ell, dtype=gram.dtype, device=gram.device)
    system = torch.where(live[..., None, None], gram + lam[..., None, None] * eye, eye.expand_as(gram))
    factor, info = torch.linalg.cholesky_ex(system)
    if bool((info != 0).any()):
        return torch.linalg.pinv(system, hermitian=True) @ cross
    return torch.cholesky_solve(cross, factor)


def statistics_rwr_update(
    stats,
    steps: int | torch.Tensor,
    log_weights: torch.Tensor | None = None,
    ridge: float = DEFAULT_RIDGE,
    sigma_per_step: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`rwr_update` from the trajectory statistics (§2.3.4): episodes that end early
    (``env=gym``) regress the Lₙ steps they took.

    With sₙ the normalised episode weights, G = Σₙ sₙ Gₙ and C = Σₙ sₙ Bₙ (the statistics'
    Σₜ φφᵀ and Σₜ φaᵀ),

        M̂ = (G + λ')⁻¹ C,
        σ̂ⱼ² = Σₙ sₙ Qₙⱼ(M̂) / Σₙ sₙ Lₙ,   Σₙ sₙ Qₙⱼ(M̂) = Σₙ sₙ Aₙⱼ − 2 M̂ⱼᵀCⱼ + M̂ⱼᵀ G M̂ⱼ,

    the maximiser of Σₙ sₙ Σ_{t<Lₙ} log π(aₜⁿ|sₜⁿ; M, σ): ∂/∂σⱼ = Σₙ sₙ (Qₙⱼ/σⱼ³ − Lₙ/σⱼ) = 0. With
    every Lₙ = T it is :func:`rwr_update`'s σ̂² (Σₙ sₙ = 1); ``sigma_per_step=False`` drops the
    division (the printed formula). The residual sum is a difference of terms of size A (the
    cancellation of :mod:`pgpe_rl.estimators.reinforce`'s statistics form): pass float64; a
    negative result of rounding is set to 0.

    Args:
        stats: (G, B, A) per trajectory, ``[*B, N, ℓ, ℓ]``, ``[*B, N, ℓ, k]``, ``[*B, N, k]``.
        steps: T, or T per trajectory ``[*B, N]`` (an integer tensor, every entry ≥ 1).
        log_weights, ridge, sigma_per_step: as :func:`rwr_update`.

    Returns:
        ``(mu [*B, ℓ, k], sigma [*B, k])``.
    """
    if len(stats) != 3 or stats[0].ndim < 3 or stats[1].ndim < 1:
        raise ValueError("stats must be (gram [*B, N, ℓ, ℓ], features_action [*B, N, ℓ, k], action_sq [*B, N, k]); got "
                         f"{[tuple(x.shape) for x in stats]}")
    gram_n, cross_n, asq_n = stats
    batch = gram_n.shape[:-3]
    n = check_statistics_shapes(stats, steps, batch, gram_n.shape[-1], cross_n.shape[-1])
    if n == 0:
        raise ValueError("no records (N = 0)")
    if not ridge >= 0:
        raise ValueError(f"ridge must be ≥ 0; got {ridge!r}")
    check_statistics_finite(stats)
    if log_weights is not None:
        check_log_weights(log_weights, batch, n)
    s = _normalized_weights(log_weights, asq_n[..., 0])  # [*B, N]
    gram = (s[..., None, None] * gram_n).sum(-3)
    cross = (s[..., None, None] * cross_n).sum(-3)
    mu = _m_step_mean(gram, cross, ridge)
    sq = (s[..., None] * asq_n).sum(-2)  # Σₙ sₙ Aₙ, [*B, k]
    var = (sq - (mu * (2.0 * cross - gram @ mu)).sum(-2)).clamp(min=0.0)
    if sigma_per_step:  # Σₙ sₙ Lₙ (T when every Lₙ = T: Σₙ sₙ = 1)
        var = var / ((s * steps.to(s.dtype)).sum(-1, keepdim=True) if isinstance(steps, torch.Tensor) else steps)
    return mu, var.sqrt()
