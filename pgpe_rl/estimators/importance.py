"""Importance weights for sample reuse (§4.2), in log space.

w(θ) = p(θ|ρ) / p(θ|ρ′) is never formed as a ratio: log w = log p(θ|ρ) − log p(θ|ρ′), and
truncation, self-normalisation and the effective sample size all work on log w.
"""

from __future__ import annotations

import math
from typing import Literal

import torch

from pgpe_rl.estimators._checks import (
    check_finite,
    check_hyper_params,
    check_log_weights,
    check_per_sample,
    check_samples,
)
from pgpe_rl.estimators._fused import fused_applicable, fused_iw_pgpe_ob
from pgpe_rl.estimators.baselines import BaselineLike
from pgpe_rl.estimators.pgpe import RhoGradient, pgpe_gradient, pgpe_optimal_baseline
from pgpe_rl.estimators.scores import hyper_log_prob

__all__ = [
    "log_importance_weights",
    "mixture_log_prob",
    "truncate_log_weights",
    "self_normalize_log_weights",
    "effective_sample_size",
    "max_ess_window",
    "log_importance_weight_range",
    "iw_pgpe_gradient",
    "iw_pgpe_ob_gradient",
]

# N·d per trial from which method="auto" takes the fused path (see iw_pgpe_ob_gradient)
_FUSED_MIN_ELEMENTS = 4096


def log_importance_weights(
    theta: torch.Tensor, eta: torch.Tensor, tau: torch.Tensor, sample_log_prob: torch.Tensor
) -> torch.Tensor:
    """log w(θₙ) = log p(θₙ|ρ) − log p(θₙ|ρ′) (§4.2.1).

    Args:
        theta: ``[*B, N, d]`` reused samples.
        eta, tau: the target ρ, ``[*B, d]``.
        sample_log_prob: log p(θₙ|ρ′) recorded when θₙ was drawn, ``[*B, N]``. It must be
            computed by :func:`pgpe_rl.estimators.scores.hyper_log_prob` (same constants), so
            that ρ′ = ρ gives log w = 0 exactly.

    Returns:
        ``[*B, N]``.
    """
    check_hyper_params(eta, tau)
    n = check_samples(theta, eta)
    check_per_sample("sample_log_prob", sample_log_prob, eta.shape[:-1], n)
    check_finite("sample_log_prob", sample_log_prob)
    return hyper_log_prob(theta, eta, tau) - sample_log_prob


def mixture_log_prob(
    theta: torch.Tensor, sampler_eta: torch.Tensor, sampler_tau: torch.Tensor, groups: torch.Tensor | None = None
) -> torch.Tensor:
    """log q̄(θₙ), q̄ = Σⱼ (nⱼ/N) p(·|ρ′ⱼ): the density of the window's mixture of samplers.

    Used in place of log p(θₙ|ρ′ₙ) in :func:`log_importance_weights`, w(θₙ) = p(θₙ|ρ)/q̄(θₙ) is
    the *balance heuristic* of multiple importance sampling (Veach & Guibas 1995; for policy
    gradients Jie & Abbeel 2010): every record is weighed against all the samplers that drew the
    window (nⱼ records from sampler j, N in all), not only its own. The estimate stays unbiased
    (E over the samplers of Σₙ w f / N = E_{p(·|ρ)} f, the draws being stratified by sampler), and
    a record drawn where its own sampler was thin but another's was not no longer gets a huge
    weight. Not in the thesis (§4.2.1 weighs each record against its own ρ′).

    Args:
        theta: ``[*B, N, d]`` the window's samples.
        sampler_eta, sampler_tau: ``[*B, N, d]``, the ρ′ = (η′, τ′) that drew each record (the
            records' ``sampler_eta``/``sampler_tau``; a diagonal Gaussian, so not for records
            re-expressed by :func:`pgpe_rl.envs.remap_records`).
        groups: optional ``[N]`` integer labels of records that share a sampler in every trial
            (the records' iteration): the mixture is then summed over the J distinct samplers
            (O(J·N·d)) instead of over all N records' (O(N²·d)); checked.

    Returns:
        ``[*B, N]``. With one sampler it is log p(θ|ρ′) (to rounding).
    """
    if sampler_eta.shape != theta.shape or sampler_tau.shape != theta.shape:
        raise ValueError(f"sampler_eta and sampler_tau must have theta's shape [*B, N, d] = {list(theta.shape)}; "
                         f"got {tuple(sampler_eta.shape)} and {tuple(sampler_tau.shape)}")
    n = theta.shape[-2]
    check_hyper_params(sampler_eta, sampler_tau, names=("sampler_eta", "sampler_tau"))
    check_finite("theta", theta)
    if groups is None:
        first = torch.arange(n, device=theta.device)
        log_counts = torch.zeros(n, dtype=theta.dtype, device=theta.device)
    else:
        if tuple(groups.shape) != (n,):
            raise ValueError(f"groups must have shape [N] = [{n}]; got {tuple(groups.shape)}")
        labels, inverse, counts = torch.unique(groups, return_inverse=True, return_counts=True)
        first = torch.full((len(labels),), n, dtype=torch.int64, device=theta.device).scatter_reduce(
            0, inverse, torch.arange(n, device=theta.device), reduce="amin")
        # record n's sampler is the one of record first[inverse[n]]
        for x, name in ((sampler_eta, "sampler_eta"), (sampler_tau, "sampler_tau")):
            if not torch.equal(x, x[..., first[inverse], :]):
                raise ValueError(f"groups: records with the same label must share their sampler; {name} differs within a group")
        log_counts = counts.to(theta.dtype).log()
    eta_j, tau_j = sampler_eta[..., first, :], sampler_tau[..., first, :]  # [*B, J, d]
    # log p(θₙ|ρ′ⱼ) for every sampler j and record n: [*B, J, N]
    log_q = hyper_log_prob(theta.unsqueeze(-3), eta_j, tau_j)
    return torch.logsumexp(log_q + log_counts[:, None], dim=-2) - math.log(n)


def truncate_log_weights(
    log_weights: torch.Tensor, c: float | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight truncation w ← min{w, c} (Wawrzynski 2009; §4.3.2 and §4.3.3 use c = 2), in log space.

    Args:
        log_weights: ``[*B, N]``.
        c: the cap, > 0; ``None`` or ``math.inf`` leaves the weights unchanged (bit for bit).

    Returns:
        ``(truncated log-weights, mask of the truncated samples)``.
    """
    if c is None or c == math.inf:
        return log_weights, torch.zeros_like(log_weights, dtype=torch.bool)
    if not c > 0:
        raise ValueError(f"truncation c must be > 0 (or None for none); got {c!r}")
    log_c = math.log(c)
    return log_weights.clamp(max=log_c), log_weights > log_c


def self_normalize_log_weights(log_weights: torch.Tensor) -> torch.Tensor:
    """Self-normalised weights w̃ₙ = N wₙ / Σₘ wₘ (mean 1), in log space (Shelton 2001).

    Self-normalisation trades a small O(1/N) bias for robustness to the scale of w; it is an
    option, not the thesis' IW-PGPE.
    """
    n = log_weights.shape[-1]
    return log_weights - torch.logsumexp(log_weights, -1, keepdim=True) + math.log(n)


def effective_sample_size(log_weights: torch.Tensor) -> torch.Tensor:
    """Kish's effective sample size (Σw)² / Σw², in log space: ``[*B, N] → [*B]``.

    Equals N for equal weights and 1 when a single weight dominates.
    """
    return torch.exp(
        2.0 * torch.logsumexp(log_weights, -1) - torch.logsumexp(2.0 * log_weights, -1)
    )


def max_ess_window(log_weights: torch.Tensor, iteration: torch.Tensor) -> torch.Tensor:
    """The reuse window sized by effective sample size (beyond the thesis; issue 13): per trial,
    the records of the newest K iterations of those given, K maximising Kish's ESS of their
    weights, (Σ w)²/Σ w² (:func:`effective_sample_size`); the smallest such K on a tie.

    An old iteration whose records weigh little at the current ρ adds to the ESS; one that holds
    a few large weights (a stale sampler the search has moved away from) lowers it, and is left
    out together with every older one. With weights truncated at c (§4.3.3) no record outweighs
    the others by more than c/min w, so K is then mostly the whole window.

    Args:
        log_weights: ``[*B, N]`` log wₙ after any truncation; −inf allowed, NaN and +inf not.
        iteration: ``[*B, N]`` or ``[N]`` integer iteration of each record (any order).

    Returns:
        ``[*B, N]`` bool: the records kept (always the newest iteration's).
    """
    check_log_weights(log_weights, log_weights.shape[:-1], log_weights.shape[-1])
    iteration = iteration.expand_as(log_weights)
    w = (log_weights - log_weights.amax(-1, keepdim=True)).exp()  # ≤ 1, one of them 1 per trial
    its, where = torch.unique(iteration, return_inverse=True)  # ascending
    age = its.numel() - 1 - where  # 0: the newest iteration
    sums = w.new_zeros((*w.shape[:-1], its.numel()))
    s1 = sums.scatter_add(-1, age, w).cumsum(-1)  # Σ w over the newest k = 1, 2, … iterations
    s2 = sums.scatter_add(-1, age, w * w).cumsum(-1)
    ess = s1.square() / s2.clamp_min(torch.finfo(w.dtype).tiny)  # [*B, K]
    best = ess.argmax(-1, keepdim=True)  # the first maximum: the smallest K
    return iteration >= its.flip(0)[best]  # from the oldest iteration kept on


def log_importance_weight_range(
    eta: torch.Tensor, tau: torch.Tensor, eta_p: torch.Tensor, tau_p: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(log inf_θ w(θ), log sup_θ w(θ)) for w = p(θ|ρ)/p(θ|ρ′), diagonal Gaussians, exact: the
    w_min and w_max of Thms 4.1 and 4.3.

    Per coordinate the log-ratio log(τ′/τ) − (θ−η)²/(2τ²) + (θ−η′)²/(2τ′²) is a quadratic in θ
    whose stationary value is log(τ′/τ) + (η − η′)²/(2(τ′² − τ²)). With τ < τ′ it is concave:
    that value is the sup and the inf is 0 (−inf in log space). With τ > τ′ it is convex: the
    value is the inf and the sup is +inf. With τ = τ′ the ratio is constant 1 if η = η′ and
    unbounded both ways otherwise. So a finite w_max and a positive w_min never hold together
    unless ρ = ρ′ (the thesis' Table 4.1 uses the empirical extremes instead).

    Args:
        eta, tau: target ρ, ``[*B, d]``; eta_p, tau_p: sampling ρ′, same shape.

    Returns:
        ``(log_w_min [*B], log_w_max [*B])``.
    """
    d2 = (eta - eta_p).square()
    gap = tau_p.square() - tau.square()
    safe_gap = torch.where(gap != 0, gap, torch.ones_like(gap))
    value = (tau_p.log() - tau.log()) + d2 / (2.0 * safe_gap)
    inf = torch.full_like(value, math.inf)
    same = (gap == 0) & (d2 == 0)
    lo = torch.where(gap < 0, value, torch.where(same, torch.zeros_like(value), -inf))
    hi = torch.where(gap > 0, value, torch.where(same, torch.zeros_like(value), inf))
    return lo.sum(-1), hi.sum(-1)


def iw_pgpe_gradient(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    sample_log_prob: torch.Tensor,
    baseline: BaselineLike = 0.0,
    truncation: float | None = None,
    self_normalize: bool = False,
) -> RhoGradient:
    """Importance-weighted PGPE (§4.2.1, with a baseline §4.2.2).

    ∇ρĴ_IW = 1/N′ Σₙ w(θ′ₙ) (R(h′ₙ) − b) ∇ρ log p(θ′ₙ|ρ), w = p(θ|ρ)/p(θ|ρ′),
    optionally with w truncated (min{w, c}) and/or self-normalised, in that order.

    Returns:
        :class:`RhoGradient`.
    """
    log_w = log_importance_weights(theta, eta, tau, sample_log_prob)
    log_w, _ = truncate_log_weights(log_w, truncation)
    if self_normalize:
        log_w = self_normalize_log_weights(log_w)
    return pgpe_gradient(theta, returns, eta, tau, baseline, log_w)


def iw_pgpe_ob_gradient(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    sample_log_prob: torch.Tensor,
    truncation: float | None = None,
    method: Literal["auto", "fused", "composed"] = "auto",
    chunk_elements: int | None = None,
) -> tuple[RhoGradient, torch.Tensor]:
    """IW-PGPE with the optimal constant baseline (Thm 4.2): the thesis' proposed method.

    b* = Σ Rₙ wₙ² ‖∇ρ log p(θₙ|ρ)‖² / Σ wₙ² ‖∇ρ log p(θₙ|ρ)‖², then the IW gradient with b*.
    With ``truncation=c`` the truncated weights min{w, c} are used in both (Truncated
    IW-PGPE-OB, §4.3.3).

    Two implementations, which give the same numbers up to float rounding, and a rule between them:

    * ``"composed"``: :func:`log_importance_weights`, :func:`truncate_log_weights`,
      :func:`pgpe_optimal_baseline`, :func:`pgpe_gradient` in turn (about ten ``[*B, N, d]``
      temporaries, θ read three times). With ρ′ = ρ it equals PGPE-OB to the bit.
    * ``"fused"``: one pass over θ in chunks (:mod:`pgpe_rl.estimators._fused`): no
      ``[*B, N, d]`` temporaries, each weight shifted by its chunk's largest log-weight, the
      baseline applied at the end through Σ w (R − b) x = Σ w R x − b Σ w x, inputs validated by
      one finiteness check (bad inputs then go to the composition, which raises its usual
      errors). 3× (N·d = 10⁴) to 35× (N·d ≥ 10⁷) faster than the composition, within ~1.3× of
      the fastest bare torch expression (``benchmarks/estimator.py``). Where one record holds
      most of b*'s mass (a stale θ, untruncated), its coefficients are formed in log space
      around that record and applied in a second pass: accurate to float rounding for any
      finite log-weights (the composition forms w_k (R_k − b*) from a rounded b*, which costs
      up to ~√eps relative in between; both are finite, and exactly the limit at log w ≥ 10³).
    * ``"auto"`` (default): ``"fused"`` from N·d ≥ 4096 per trial, ``"composed"`` below. Below,
      the composition is ~2.5× slower but only by ~0.2 ms a call, and it keeps its exact
      identities (ρ′ = ρ gives PGPE-OB to the bit), which small-problem tests rely on. It also
      takes the composition where autograd must flow through the inputs or their dtypes differ.

    Args:
        theta, returns, eta, tau, sample_log_prob: as :func:`iw_pgpe_gradient`.
        truncation: c of min{w, c}, or ``None``.
        method: see above.
        chunk_elements: elements of one chunk buffer of the fused path, all trials together
            (a tuning knob; ``None``: 512 KiB of the dtype).

    Returns:
        ``(gradient, baseline [*B])``.
    """
    if method not in ("auto", "fused", "composed"):
        raise ValueError(f"method must be 'auto', 'fused' or 'composed'; got {method!r}")
    if method != "composed" and fused_applicable(theta, returns, eta, tau, sample_log_prob):
        if method == "fused" or theta.shape[-2] * theta.shape[-1] >= _FUSED_MIN_ELEMENTS:
            out = fused_iw_pgpe_ob(theta, returns, eta, tau, sample_log_prob, truncation, chunk_elements)
            if out is not None:
                return RhoGradient(out[0], out[1]), out[2]
    log_w = log_importance_weights(theta, eta, tau, sample_log_prob)
    log_w, _ = truncate_log_weights(log_w, truncation)
    b = pgpe_optimal_baseline(theta, returns, eta, tau, log_w)
    return pgpe_gradient(theta, returns, eta, tau, b, log_w), b
