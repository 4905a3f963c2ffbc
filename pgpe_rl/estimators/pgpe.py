"""PGPE gradient estimators (Eq. 2.4, §3.3, §3.4.1, §4.2).

All estimators here have the form

    ∇η Ĵ = 1/N Σₙ c^η_n ∇η log p(θₙ|ρ),   ∇τ Ĵ = 1/N Σₙ c^τ_n ∇τ log p(θₙ|ρ),

with coefficients c = w (R − b) (elementwise per coordinate when the baseline is
per-coordinate). Plain PGPE has w = 1, b = 0 (Eq. 2.4); baselines are §3.3.1 (moving average),
Thm 3.4 (optimal); importance weighting is §4.2.1 (IW-PGPE) and Thm 4.2 (IW-PGPE-OB).
NIW-PGPE (§4.2.1) is :func:`pgpe_gradient` applied to reused samples without weights: it is
inconsistent on purpose.

Shapes: θ ``[*B, N, d]``, returns ``[*B, N]``, η and τ ``[*B, d]``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from pgpe_rl.estimators._checks import check_inputs, check_per_sample
from pgpe_rl.estimators.baselines import (
    BaselineLike,
    advantage_coefficients,
    optimal_constant_baseline,
    scaled_advantage_coefficients,
    unscale,
)
from pgpe_rl.estimators.scores import hyper_log_prob_terms, hyper_score

__all__ = [
    "RhoGradient",
    "score_gradient",
    "score_surrogate",
    "pgpe_gradient",
    "pgpe_optimal_baseline",
    "pgpe_optimal_baseline_per_coordinate",
    "pgpe_optimal_baseline_blockwise",
    "symmetric_split",
    "symmetric_coefficients",
    "symmetric_pgpe_gradient",
    "symmetric_optimal_baseline",
]


class RhoGradient(NamedTuple):
    """∇ρĴ split into its η and τ blocks, each ``[*B, d]``."""

    eta: torch.Tensor
    tau: torch.Tensor

    def norm(self) -> torch.Tensor:
        """‖∇ρĴ‖ over both blocks, per trial: ``[*B]``."""
        return torch.sqrt(self.eta.square().sum(-1) + self.tau.square().sum(-1))


def _validate(theta, returns, eta, tau, log_weights=None) -> int:
    n = check_inputs(theta, returns, eta, tau)
    if log_weights is not None:
        check_per_sample("log_weights", log_weights, eta.shape[:-1], n)
    return n


def score_gradient(
    score_eta: torch.Tensor,
    score_tau: torch.Tensor,
    coef_eta: torch.Tensor,
    coef_tau: torch.Tensor,
) -> RhoGradient:
    """1/N Σₙ cₙ ∇ρ log p(θₙ|ρ) for given coefficients (the common core of Eq. 2.4 and its
    baseline and importance-weighted variants).

    Args:
        score_eta, score_tau: ``[*B, N, d]``.
        coef_eta, coef_tau: broadcastable to ``[*B, N, d]``.

    Returns:
        :class:`RhoGradient` of ``[*B, d]`` blocks.
    """
    return RhoGradient((coef_eta * score_eta).mean(-2), (coef_tau * score_tau).mean(-2))


def score_surrogate(
    theta: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    coef_eta: torch.Tensor,
    coef_tau: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The surrogate whose autograd gradient is :func:`score_gradient` (the readable form of the
    PGPE estimators: §2.3.3's log-density, differentiated by autograd instead of by hand).

    S(ρ) = 1/N Σₙ Σᵢ (c^η_{n,i} log N(θₙᵢ; ηᵢ, sg τᵢ) + c^τ_{n,i} log N(θₙᵢ; sg ηᵢ, τᵢ)),
    sg = stop-gradient, with coefficients held constant: ∇η S = 1/N Σₙ c^η ∇η log p(θₙ|ρ) and
    ∇τ S = 1/N Σₙ c^τ ∇τ log p(θₙ|ρ), the estimate (Eq. 2.4 with c = w (R − b)).

    Args:
        theta: ``[*B, N, d]``; eta, tau: ``[*B, d]`` (the tensors to differentiate);
        coef_eta, coef_tau: broadcastable to ``[*B, N, d]``, without gradient.

    Returns:
        ``(S_eta, S_tau)``, each ``[*B, d]``: the two blocks' terms per coordinate (S is their
        sum over both blocks and coordinates).
    """
    lp_eta = hyper_log_prob_terms(theta, eta, tau.detach())
    lp_tau = hyper_log_prob_terms(theta, eta.detach(), tau)
    return (coef_eta * lp_eta).mean(-2), (coef_tau * lp_tau).mean(-2)


def pgpe_gradient(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    baseline: BaselineLike = 0.0,
    log_weights: torch.Tensor | None = None,
) -> RhoGradient:
    """The PGPE gradient estimate (Eq. 2.4), with a baseline (§3.3.1) and importance weights
    (§4.2.1–4.2.2) when given.

    ∇ρĴ = 1/N Σₙ wₙ (R(hₙ) − b) ∇ρ log p(θₙ|ρ), with the scores of §2.3.3.

    Args:
        theta: ``[*B, N, d]`` parameters the episodes ran with.
        returns: ``[*B, N]`` discounted returns R(hₙ).
        eta, tau: ρ, ``[*B, d]`` each.
        baseline: b, in any form of :mod:`pgpe_rl.estimators.baselines` (default 0: plain PGPE).
        log_weights: log wₙ (``[*B, N]``) for IW-PGPE, already truncated/normalised if wanted
            (:mod:`pgpe_rl.estimators.importance`); ``None`` means w ≡ 1 (PGPE, or NIW-PGPE on
            reused samples). Weights beyond the floating-point range give no NaN: the sums are
            scaled by exp(−max log w) over the samples with a non-zero advantage and the scale is
            applied last (±inf where the estimate itself overflows).

    Returns:
        :class:`RhoGradient` with ``eta`` and ``tau`` blocks of shape ``[*B, d]``.
    """
    _validate(theta, returns, eta, tau, log_weights)
    f_eta, f_tau = hyper_score(theta, eta, tau)
    # w (R − b) = exp(s) ĉ with a scale s where the weights could overflow (log space to the end)
    c_eta, c_tau, s_eta, s_tau = scaled_advantage_coefficients(returns, baseline, log_weights)
    g = score_gradient(f_eta, f_tau, c_eta, c_tau)
    if s_eta is None:
        return g
    return RhoGradient(unscale(g.eta, s_eta.squeeze(-2)), unscale(g.tau, s_tau.squeeze(-2)))


def pgpe_optimal_baseline(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    leave_one_out: bool = False,
) -> torch.Tensor:
    """The optimal constant baseline for PGPE (Thm 3.4) and IW-PGPE (Thm 4.2), estimated from
    the samples.

    b* = Σₙ wₙ² Rₙ ‖∇ρ log p(θₙ|ρ)‖² / Σₙ wₙ² ‖∇ρ log p(θₙ|ρ)‖²  (w ≡ 1 for Thm 3.4),

    the sample version of E[R w² ‖∇ρ log p‖²] / E[w² ‖∇ρ log p‖²], with ‖·‖ over all 2d
    coordinates of ρ = (η, τ). Computed in log space (weights with logits 2 log w + log ‖f‖²),
    so it never under- or overflows; see :func:`weighted_mean_log_space` for the fallback when
    the denominator is exactly zero.

    As in the thesis (§4.3) the plug-in estimate uses the same samples as the gradient, which
    biases the gradient by O(1/N). ``leave_one_out=True`` gives each sample the baseline
    estimated from the others, b₋ₙ, which keeps the estimator exactly unbiased (not in the
    thesis).

    Args:
        theta, returns, eta, tau: as :func:`pgpe_gradient`.
        log_weights: log wₙ for Thm 4.2, or ``None``.
        leave_one_out: see above.

    Returns:
        ``[*B]`` (plug-in) or ``[*B, N]`` (leave-one-out), ready to pass as ``baseline``.
    """
    _validate(theta, returns, eta, tau, log_weights)
    f_eta, f_tau = hyper_score(theta, eta, tau)
    q = f_eta.square().sum(-1) + f_tau.square().sum(-1)
    return optimal_constant_baseline(returns, q, log_weights, leave_one_out)


def _per_coordinate(returns, f, log_weights, leave_one_out) -> torch.Tensor:
    # one baseline per coordinate: each coordinate's samples on the last dim, [*B, d, N]
    q = f.square().transpose(-1, -2)
    values = returns.unsqueeze(-2).expand_as(q)
    lw = None if log_weights is None else log_weights.unsqueeze(-2).expand_as(q)
    b = optimal_constant_baseline(values, q, lw, leave_one_out)
    return b.transpose(-1, -2) if leave_one_out else b.unsqueeze(-2)  # [*B, N, d] or [*B, 1, d]


def pgpe_optimal_baseline_per_coordinate(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    leave_one_out: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-coordinate optimal baselines: Thm 3.4 / Thm 4.2 applied to each of the 2d coordinates
    of ρ separately (the component-wise baseline of Peters & Schaal 2008).

    bᵢ^η = Σₙ wₙ² Rₙ (∇ηᵢ log p)² / Σₙ wₙ² (∇ηᵢ log p)², and likewise for τᵢ. Each coordinate's
    estimator has the smallest variance over constant baselines, so the total variance (the
    trace, Eq. 3.1) is no larger than with the single b* of Thm 3.4.

    Returns:
        ``(b_eta, b_tau)``, each ``[*B, 1, d]`` (plug-in) or ``[*B, N, d]`` (leave-one-out),
        ready to pass as ``baseline=(b_eta, b_tau)``.
    """
    _validate(theta, returns, eta, tau, log_weights)
    f_eta, f_tau = hyper_score(theta, eta, tau)
    return (
        _per_coordinate(returns, f_eta, log_weights, leave_one_out),
        _per_coordinate(returns, f_tau, log_weights, leave_one_out),
    )


def pgpe_optimal_baseline_blockwise(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    leave_one_out: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One optimal constant baseline per block of ρ: Thm 3.4 / Thm 4.2 applied to the η block
    and to the τ block separately.

    b^η = Σₙ wₙ² Rₙ ‖∇η log p‖² / Σₙ wₙ² ‖∇η log p‖², and likewise b^τ. These are the baselines
    the proofs of Thms 3.5 and 4.3 use, and with symmetric samples (§3.4.1) drawn from ρ, b^τ
    equals :func:`symmetric_optimal_baseline` (b^η then cancels), which is why the reuse
    variant of symmetric sampling uses them.

    Returns:
        ``(b_eta, b_tau)``, each ``[*B]`` (plug-in) or ``[*B, N]`` (leave-one-out), ready to
        pass as ``baseline=(b_eta, b_tau)``.
    """
    _validate(theta, returns, eta, tau, log_weights)
    f_eta, f_tau = hyper_score(theta, eta, tau)
    return (
        optimal_constant_baseline(returns, f_eta.square().sum(-1), log_weights, leave_one_out),
        optimal_constant_baseline(returns, f_tau.square().sum(-1), log_weights, leave_one_out),
    )


def symmetric_split(
    theta: torch.Tensor, returns: torch.Tensor, eta: torch.Tensor, tau: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Split symmetric samples (layout of ``docs/DESIGN.md``) into (θ⁺, R⁺, R⁻), checking that
    θ⁻ₚ = 2η − θ⁺ₚ up to rounding.

    Args:
        theta: ``[*B, 2P, d]`` laid out as ``[θ⁺₁ … θ⁺_P, θ⁻₁ … θ⁻_P]``.
        returns: ``[*B, 2P]`` in the same order.

    Returns:
        ``(theta_plus [*B, P, d], r_plus [*B, P], r_minus [*B, P])``.
    """
    n = _validate(theta, returns, eta, tau)
    if n % 2:
        raise ValueError(f"symmetric sampling needs an even number of samples (pairs); got N = {n}")
    p = n // 2
    plus, minus = theta[..., :p, :], theta[..., p:, :]
    scale = plus.abs() + minus.abs() + eta.abs().unsqueeze(-2) + 1.0
    err = ((plus + minus - 2.0 * eta.unsqueeze(-2)).abs() / scale).amax()
    if err > 64 * torch.finfo(theta.dtype).eps:
        raise ValueError(
            "symmetric sampling expects theta laid out as [θ⁺₁…θ⁺_P, θ⁻₁…θ⁻_P] with "
            f"θ⁻ₚ = 2η − θ⁺ₚ (P = {p}); the samples are not mirror images around eta "
            f"(relative error {err.item():.3g})"
        )
    return plus, returns[..., :p], returns[..., p:]


def symmetric_coefficients(
    r_plus: torch.Tensor, r_minus: torch.Tensor, baseline: float | torch.Tensor = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Coefficients of symmetric sampling (§3.4.1), to multiply the scores of θ⁺.

    η block: (R⁺ − R⁻)/2 (the baseline cancels); τ block: (R⁺ + R⁻)/2 − b.

    Args:
        r_plus, r_minus: ``[*B, P]``.
        baseline: for the τ block: a float, ``[*B]``, ``[*B, P]`` or ``[*B, P|1, d|1]``.

    Returns:
        ``(c_eta [*B, P, 1], c_tau)`` broadcastable to ``[*B, P, d]``.
    """
    c_eta = (0.5 * (r_plus - r_minus))[..., None]
    _, c_tau = advantage_coefficients(0.5 * (r_plus + r_minus), baseline)
    return c_eta, c_tau


def symmetric_pgpe_gradient(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    baseline: float | torch.Tensor = 0.0,
) -> RhoGradient:
    """PGPE with symmetric sampling (§3.4.1, Sehnke et al. 2010), erratum resolved.

    With θ±ₚ = η ± εₚ, εₚ ~ N(0, diag τ²):

        ∇η Ĵ = 1/P Σₚ εₚ (R⁺ₚ − R⁻ₚ) / (2τ²),
        ∇τ Ĵ = 1/P Σₚ ∇τ log p(θ⁺ₚ|ρ) ((R⁺ₚ + R⁻ₚ)/2 − b).

    Erratum: the thesis prints the η-gradient divided by 2η²; the score of θ± is ±ε/τ², so the
    unbiased form divides by 2τ² (it equals the mean of the plain estimator over the pair).

    Args:
        theta: ``[*B, 2P, d]`` in the layout of ``docs/DESIGN.md``.
        returns: ``[*B, 2P]``.
        eta, tau: ``[*B, d]``.
        baseline: b of the τ block (the η block needs none): a float, ``[*B]`` (constant),
            ``[*B, P]`` (per pair, e.g. the moving average of pair means) or ``[*B, P|1, d|1]``.

    Returns:
        :class:`RhoGradient`.
    """
    plus, r_plus, r_minus = symmetric_split(theta, returns, eta, tau)
    f_eta, f_tau = hyper_score(plus, eta, tau)
    c_eta, c_tau = symmetric_coefficients(r_plus, r_minus, baseline)
    return score_gradient(f_eta, f_tau, c_eta, c_tau)


def symmetric_optimal_baseline(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    per_coordinate: bool = False,
    leave_one_out: bool = False,
) -> torch.Tensor:
    """The optimal constant baseline of the τ block under symmetric sampling (PGPE-OB-SyS).

    Only the τ block of §3.4.1 depends on b, so the variance-minimising constant is Thm 3.4
    applied to that block with the pair mean R̄ₚ = (R⁺ₚ + R⁻ₚ)/2 as the return:
    b* = Σₚ R̄ₚ ‖∇τ log p(θ⁺ₚ|ρ)‖² / Σₚ ‖∇τ log p(θ⁺ₚ|ρ)‖² (per coordinate: with (∇τᵢ log p)²).
    The thesis does not spell this out for SyS; this is the derivation of Thm 3.4 applied to the
    estimator it defines.

    Returns:
        ``[*B]`` (``[*B, P]`` leave-one-out), or ``[*B, 1, d]`` (``[*B, P, d]``) per coordinate.
    """
    plus, r_plus, r_minus = symmetric_split(theta, returns, eta, tau)
    _, f_tau = hyper_score(plus, eta, tau)
    r_bar = 0.5 * (r_plus + r_minus)
    if per_coordinate:
        return _per_coordinate(r_bar, f_tau, None, leave_one_out)
    return optimal_constant_baseline(r_bar, f_tau.square().sum(-1), None, leave_one_out)

