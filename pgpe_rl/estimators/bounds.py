"""The variance bounds of Chapters 3 and 4 as functions (Thms 3.1, 3.2, 3.4–3.7, 4.1–4.3, Cor. 4.4).

Common quantities (§3.2):

* per-step rewards r ∈ [−β, β] (Assumption A) or r ∈ [α, β], 0 < α < β (Assumption B);
* γ the discount, T the horizon; returns are then bounded by β (1 − γᵀ)/(1 − γ);
* B = Σᵢ τᵢ⁻² over the d coordinates of θ (erratum: the thesis says "dimensionality of the
  state"; the proof sums over the coordinates of θ);
* N the number of samples (N′ for reused samples), σ the REINFORCE policy deviation,
  C_T = Σₜ cₜ², D_T = Σₜ dₜ² the lower/upper bounds on Σₜ ‖sₜ‖² of Assumption C;
* w_min ≤ w(θ) ≤ w_max the importance-weight bounds of Thm 4.1 / 4.3.

"Var" is the trace of the covariance (Eq. 3.1). All arguments may be floats or tensors that
broadcast; ``tau`` is ``[*B, d]`` (B is summed over its last dim).

A note on Thms 3.5 and 4.3: their proofs set b = 0 in Thm 3.4/4.2 *for the η block alone*, so
the bounds are for the variance reduction of the η (resp. τ) block by the baseline optimal for
that block. With the single joint b* of Thm 3.4/4.2 the reduction of one block can differ;
the diagnostics and Table 4.1 report both.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = [
    "Bounds",
    "inverse_variance_trace",
    "expected_sq_score_norm",
    "excess_variance",
    "pgpe_variance_upper_bounds",
    "reinforce_variance_bounds",
    "pgpe_ob_reduction_bounds",
    "reinforce_ob_reduction_bounds",
    "ob_variance_upper_bounds",
    "iw_pgpe_variance_upper_bounds",
    "iw_pgpe_ob_reduction_bounds",
    "iw_pgpe_ob_variance_upper_bounds",
]


class Bounds(NamedTuple):
    """A pair of bounds for the η (or μ) block and the τ (or σ) block."""

    eta: torch.Tensor | float
    tau: torch.Tensor | float


def _horizon_sq(gamma, T) -> torch.Tensor | float:
    """((1 − γᵀ)/(1 − γ))², the square of the largest discounted return per unit reward."""
    gamma = torch.as_tensor(gamma, dtype=torch.float64)
    one = torch.ones_like(gamma)
    safe = torch.where(gamma == 1, 0.5 * one, gamma)
    h = torch.where(gamma == 1, torch.as_tensor(T, dtype=torch.float64) * one, (1 - safe**T) / (1 - safe))
    return h**2


def inverse_variance_trace(tau: torch.Tensor) -> torch.Tensor:
    """B = Σᵢ τᵢ⁻² (§3.2), over the last dimension."""
    return tau.pow(-2).sum(-1)


def expected_sq_score_norm(tau: torch.Tensor) -> torch.Tensor:
    """E_{p(θ|ρ)}‖∇ρ log p(θ|ρ)‖² = Σᵢ (1 + 2)/τᵢ² = 3B (proofs of Thms 3.1 and 3.5)."""
    return 3.0 * inverse_variance_trace(tau)


def excess_variance(b, b_star, mean_sq_score, n) -> torch.Tensor | float:
    """Var[∇Ĵᵇ] − Var[∇Ĵᵇ*] = (b − b*)² E[w²‖∇ρ log p‖²] / N (Thm 3.4 with w ≡ 1; Thm 4.2).

    Args:
        b: the baseline used; b_star: the optimal one; mean_sq_score: E[w²‖∇ρ log p‖²] under the
            sampling distribution (3B on-policy); n: the number of samples.
    """
    return (b - b_star) ** 2 * mean_sq_score / n


def pgpe_variance_upper_bounds(beta, gamma, T, tau, n) -> Bounds:
    """Thm 3.1 (Assumption A): Var[∇ηĴ] ≤ β²(1−γᵀ)²B / (N(1−γ)²), Var[∇τĴ] ≤ twice that."""
    eta = beta**2 * _horizon_sq(gamma, T) * inverse_variance_trace(tau) / n
    return Bounds(eta, 2 * eta)


class ReinforceBounds(NamedTuple):
    """Thm 3.2: lower and upper bounds for the μ block, an upper bound for the σ block."""

    mu_lower: torch.Tensor | float
    mu_upper: torch.Tensor | float
    sigma_upper: torch.Tensor | float


def reinforce_variance_bounds(alpha, beta, gamma, T, sigma, n, c_T, d_T) -> ReinforceBounds:
    """Thm 3.2 (Assumptions B, C; each with probability as stated there).

    Var[∇μĴ] ≥ (1−γᵀ)² L(T) / (Nσ²(1−γ)²) with L(T) = C_T α² − D_T β²/(2π);
    Var[∇μĴ] ≤ D_T β² (1−γᵀ)² / (Nσ²(1−γ)²); Var[∇σĴ] ≤ 2Tβ²(1−γᵀ)² / (Nσ²(1−γ)²).
    """
    h2 = _horizon_sq(gamma, T)
    scale = h2 / (n * sigma**2)
    big_l = c_T * alpha**2 - d_T * beta**2 / (2 * torch.pi)
    return ReinforceBounds(scale * big_l, scale * d_T * beta**2, scale * 2 * T * beta**2)


def pgpe_ob_reduction_bounds(alpha, beta, gamma, T, tau, n) -> Bounds:
    """Thm 3.5: α²(1−γᵀ)²B/(N(1−γ)²) ≤ Var[∇ηĴ] − Var[∇ηĴᵇ*] ≤ β²(1−γᵀ)²B/(N(1−γ)²).

    Returns:
        ``Bounds(eta=lower, tau=upper)`` — both for the η block (the thesis states no τ bound
        in Thm 3.5).
    """
    base = _horizon_sq(gamma, T) * inverse_variance_trace(tau) / n
    return Bounds(alpha**2 * base, beta**2 * base)


def reinforce_ob_reduction_bounds(alpha, beta, gamma, T, sigma, n, c_T, d_T) -> Bounds:
    """Thm 3.6: C_Tα²(1−γᵀ)²/(Nσ²(1−γ)²) ≤ Var[∇μĴ] − Var[∇μĴᵇ*] ≤ β²(1−γᵀ)²D_T/(Nσ²(1−γ)²).

    Returns:
        ``Bounds(eta=lower, tau=upper)``, both for the μ block.
    """
    scale = _horizon_sq(gamma, T) / (n * sigma**2)
    return Bounds(scale * c_T * alpha**2, scale * d_T * beta**2)


class OBUpperBounds(NamedTuple):
    """Thm 3.7: upper bounds on the μ/η variance with the optimal baselines."""

    pgpe: torch.Tensor | float
    reinforce: torch.Tensor | float


def ob_variance_upper_bounds(alpha, beta, gamma, T, tau, sigma, n, c_T, d_T) -> OBUpperBounds:
    """Thm 3.7: Var[∇ηĴᵇ*_PGPE] ≤ (1−γᵀ)²(β²−α²)B/(N(1−γ)²) and
    Var[∇μĴᵇ*_REINFORCE] ≤ (1−γᵀ)²(β²D_T − α²C_T)/(Nσ²(1−γ)²)."""
    h2 = _horizon_sq(gamma, T)
    return OBUpperBounds(
        h2 * (beta**2 - alpha**2) * inverse_variance_trace(tau) / n,
        h2 * (beta**2 * d_T - alpha**2 * c_T) / (n * sigma**2),
    )


def iw_pgpe_variance_upper_bounds(beta, gamma, T, tau, n, w_max) -> Bounds:
    """Thm 4.1: Var[∇ηĴ_IW] ≤ β²(1−γᵀ)²B w_max / (N′(1−γ)²); the τ bound is twice that."""
    eta = beta**2 * _horizon_sq(gamma, T) * inverse_variance_trace(tau) * w_max / n
    return Bounds(eta, 2 * eta)


class ReductionBounds(NamedTuple):
    """Thm 4.3: lower and upper bounds on the variance reduction, per block."""

    lower: Bounds
    upper: Bounds


def iw_pgpe_ob_reduction_bounds(alpha, beta, gamma, T, tau, n, w_min, w_max) -> ReductionBounds:
    """Thm 4.3: α²(1−γᵀ)²B w_min/(N′(1−γ)²) ≤ Var[∇ηĴ_IW] − Var[∇ηĴ_IWᵇ*] ≤ β²(1−γᵀ)²B w_max/(N′(1−γ)²),
    and the τ bounds are twice those."""
    base = _horizon_sq(gamma, T) * inverse_variance_trace(tau) / n
    lo, hi = alpha**2 * base * w_min, beta**2 * base * w_max
    return ReductionBounds(Bounds(lo, 2 * lo), Bounds(hi, 2 * hi))


def iw_pgpe_ob_variance_upper_bounds(alpha, beta, gamma, T, tau, n, w_min, w_max) -> Bounds:
    """Cor. 4.4: Var[∇ηĴ_IWᵇ*] ≤ (1−γᵀ)²B(β² w_max − α² w_min)/(N′(1−γ)²); τ: twice that."""
    eta = _horizon_sq(gamma, T) * inverse_variance_trace(tau) * (beta**2 * w_max - alpha**2 * w_min) / n
    return Bounds(eta, 2 * eta)
