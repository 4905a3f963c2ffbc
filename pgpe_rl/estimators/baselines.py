"""Baselines: the moving average (§3.3.1), the optimal constant baselines (Thm 3.4, Thm 4.2 and
Peters & Schaal's for REINFORCE, §3.3.1), and how a baseline enters an estimator.

A *baseline* b turns the return Rₙ of sample n into the coefficient wₙ (Rₙ − b) that multiplies
the score of that sample. Its accepted forms, relative to the trial dims ``*B``:

* a float, or a tensor of shape ``[*B]`` — one constant per trial (the thesis' baselines);
* a tensor ``[*B, N]`` — one value per sample (the moving average, leave-one-out baselines);
* a tensor ``[*B, N|1, d|1]`` — per sample and/or per coordinate of the score block;
* a pair ``(b_eta, b_tau)`` of the above — one baseline per block of ρ = (η, τ).
"""

from __future__ import annotations

import math
from typing import Union

import torch

__all__ = [
    "BaselineLike",
    "moving_average_baseline",
    "weighted_mean_log_space",
    "leave_one_out_weighted_mean_log_space",
    "advantage_coefficients",
    "scaled_advantage_coefficients",
    "optimal_constant_baseline",
]

BaselineLike = Union[float, torch.Tensor, tuple[Union[float, torch.Tensor], Union[float, torch.Tensor]]]


def moving_average_baseline(
    returns: torch.Tensor, initial: torch.Tensor | float | None, xi: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The adaptive reinforcement baseline of Williams (1992), §3.3.1.

    b(n) = ξ R(hⁿ⁻¹) + (1 − ξ) b(n − 1): sample n is compared with the exponential moving
    average of the returns *before* it, so bₙ is independent of sample n and the estimator
    stays unbiased.

    Evaluated as bₙ₊₁ = bₙ + ξ (Rₙ − bₙ), which is the same recursion and keeps bₙ exactly
    equal to R when every return equals R (so the gradient is exactly zero then).

    Args:
        returns: ``[*B, N]`` returns in sampling order.
        initial: b(1), the state carried from earlier iterations, ``[*B]`` or a float. ``None``
            means no earlier experience: b(1) = 0. (The thesis leaves b(1) open. Taking
            b(1) = R(h¹) instead would silence the first sample and bias the estimate by the
            factor (N − 1)/N; b(1) = 0 keeps it unbiased.)
        xi: ξ ∈ (0, 1]. The thesis gives no value; the configs use ξ = 0.1, the value of
            Sehnke et al.'s PGPE implementation.

    Returns:
        ``(baselines [*B, N], next_state [*B])`` with ``next_state`` = b(N + 1).
    """
    if not 0.0 < xi <= 1.0:
        raise ValueError(f"moving-average xi must be in (0, 1]; got {xi!r}")
    if returns.ndim < 1 or returns.shape[-1] == 0:
        raise ValueError(f"returns must have shape [*B, N] with N ≥ 1; got {tuple(returns.shape)}")
    batch = returns.shape[:-1]
    if initial is None:
        b = torch.zeros(batch, dtype=returns.dtype, device=returns.device)
    else:
        b = torch.as_tensor(initial, dtype=returns.dtype, device=returns.device).expand(batch).clone()
    out = torch.empty_like(returns)
    # N is the number of episodes per iteration (tens to hundreds): the recursion over
    # samples is sequential by definition; trials are batched.
    for n in range(returns.shape[-1]):
        out[..., n] = b
        b = b + xi * (returns[..., n] - b)
    return out, b


def weighted_mean_log_space(
    values: torch.Tensor, logits: torch.Tensor, fallback_logits: torch.Tensor | None = None
) -> torch.Tensor:
    """Σₙ sₙ vₙ with sₙ = softmax(logits)ₙ, computed without leaving log space.

    This is the form of every optimal constant baseline: b* = Σ R w² ‖f‖² / Σ w² ‖f‖² is the
    mean of R under weights with logits 2 log w + log ‖f‖², so weights that would underflow in
    linear space (d = 10⁴, stale samples) are fine here.

    The mean is taken around a reference value (the first entry) so that when every value
    is equal the result equals it exactly, whatever the rounding of the weights; and where one
    weight is 1 in floating point (the others are below half an ulp of 1: one sample holds the
    whole mass, e.g. a stale θ with log w = 10³) the result is exactly that sample's value, so
    that its coefficient w (R − b) is exactly 0 and not w times a rounding error of R − b.

    Fallback (documented, RELIABILITY.md): where every logit is −inf (the denominator
    Σ w²‖f‖² is exactly zero, e.g. every θ equals η), the ``fallback_logits`` are used (the
    callers pass 2 log w, i.e. the w²-weighted mean), and where those are also all −inf (or
    absent) the plain mean. No NaN is produced.

    Args:
        values: ``[*B, N]``.
        logits: ``[*B, N]``, may hold −inf.
        fallback_logits: ``[*B, N]`` or ``None``.

    Returns:
        ``[*B]``.
    """
    dead = torch.isneginf(logits).all(-1, keepdim=True)
    if fallback_logits is not None:
        logits = torch.where(dead, fallback_logits, logits)
        dead = torch.isneginf(logits).all(-1, keepdim=True)
    logits = torch.where(dead, torch.zeros_like(logits), logits)
    s = torch.softmax(logits, dim=-1)
    ref = values[..., :1]
    out = ref[..., 0] + (s * (values - ref)).sum(-1)
    top, idx = s.max(-1, keepdim=True)
    return torch.where(top[..., 0] == 1.0, values.gather(-1, idx)[..., 0], out)


def leave_one_out_weighted_mean_log_space(values: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """For each n, Σ_{m≠n} s⁽ⁿ⁾ₘ vₘ with s⁽ⁿ⁾ = softmax over the logits of the *other* samples.

    The leave-one-out optimal baseline b₋ₙ does not depend on sample n, so the estimator
    with it is exactly unbiased (the plug-in b* of the thesis, estimated from all samples
    including n, has an O(1/N) bias; the thesis notes this in §4.3). O(N): prefix and suffix
    sums, shifted by the largest logit among the others (the second largest for the argmax)
    so that nothing underflows. Where no other sample has a finite logit (N = 1, or all other
    weights are zero), the plain mean of the other values is used, and 0 when N = 1.

    Args:
        values: ``[*B, N]``.
        logits: ``[*B, N]``.

    Returns:
        ``[*B, N]``.
    """
    n = values.shape[-1]
    if n == 1:
        return torch.zeros_like(values)
    top2 = logits.topk(2, dim=-1)
    is_max = torch.zeros_like(logits, dtype=torch.bool).scatter_(-1, top2.indices[..., :1], True)
    ref = values[..., :1]
    centered = values - ref

    def excl_sum(x: torch.Tensor) -> torch.Tensor:
        # Σ_{m≠n} xₘ without subtracting xₙ from a total (no cancellation, no inf − inf).
        zero = torch.zeros_like(x[..., :1])
        prefix = torch.cat([zero, x.cumsum(-1)[..., :-1]], -1)
        suffix = torch.cat([x.flip(-1).cumsum(-1).flip(-1)[..., 1:], zero], -1)
        return prefix + suffix

    out = []
    for shift, drop_max in ((top2.values[..., :1], False), (top2.values[..., 1:2], True)):
        shift = torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))
        e = torch.exp(logits - shift)
        if drop_max:
            # pass for the argmax itself: its own term is excluded (and may overflow here)
            e = torch.where(is_max, torch.zeros_like(e), e)
        den = excl_sum(e)
        num = excl_sum(e * centered)
        plain = excl_sum(centered) / (n - 1)
        safe_den = torch.where(den > 0, den, torch.ones_like(den))
        out.append(torch.where(den > 0, num / safe_den, plain))
    return ref + torch.where(is_max, out[1], out[0])


def _expand(b: float | torch.Tensor, like: torch.Tensor, nb: int, blockwise: bool) -> torch.Tensor:
    """Bring a baseline to a shape broadcastable against ``[*B, N, d]`` (see module doc)."""
    b = torch.as_tensor(b, dtype=like.dtype, device=like.device)
    if b.ndim == 0:
        return b
    if b.ndim == nb:
        return b[..., None, None]
    if b.ndim == nb + 1:
        return b[..., None]
    if b.ndim == nb + 2:
        return b
    raise ValueError(
        f"a baseline{' block' if blockwise else ''} must be a float or have shape [*B], [*B, N] "
        f"or [*B, N|1, d|1] with *B = {list(like.shape[:nb])}; got {tuple(b.shape)}"
    )


def _may_overflow(log_weights: torch.Tensor) -> bool:
    """Whether the weights exp(log w) may overflow in products with returns and scores: the
    largest log-weight exceeds ¼ of the log of the dtype's largest value (22 in float32, 177 in
    float64). Below that, the weights are formed as they are (and the arithmetic keeps its bits)."""
    return bool(log_weights.amax() > 0.25 * math.log(torch.finfo(log_weights.dtype).max))


def unscale(x: torch.Tensor, log_scale: torch.Tensor | None) -> torch.Tensor:
    """exp(log_scale) · x, with 0 where x is 0 (so that an infinite scale gives ±inf, never
    0 · inf = NaN); ``log_scale=None`` means a scale of 1.

    Where exp(log_scale) alone overflows or underflows (log_scale beyond ±709 in float64, ±88 in
    float32) the product is formed in log space, sign(x) · exp(log|x| + log_scale), so that a
    finite result (a tiny x on a huge scale) stays finite; elsewhere it is the plain product."""
    if log_scale is None:
        return x
    scale = log_scale.exp()
    plain = x * scale
    out_of_range = (scale == 0) | torch.isinf(scale)
    if bool(out_of_range.any()):
        logged = torch.sign(x) * (x.abs().log() + log_scale).exp()
        plain = torch.where(out_of_range, logged, plain)
    return torch.where(x == 0, x, plain)


def _advantages(returns: torch.Tensor, baseline: BaselineLike) -> tuple[torch.Tensor, torch.Tensor]:
    nb = returns.ndim - 1
    r = returns[..., None]
    if isinstance(baseline, tuple):
        b_eta, b_tau = (_expand(b, returns, nb, True) for b in baseline)
    else:
        b_eta = b_tau = _expand(baseline, returns, nb, False)
    return r - b_eta, r - b_tau


def _scale_out(log_w: torch.Tensor, adv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(ĉ, m) with w · adv = exp(m) ĉ: m = the largest log-weight among the samples whose
    advantage is not zero (per trial and column of ``adv``), so ĉ ∈ [−|adv|, |adv|]. A sample
    whose advantage is exactly 0 does not set the scale: with a dominant weight the optimal
    baseline is that sample's return (:func:`weighted_mean_log_space`), and the estimate is
    carried by the other samples, whose weights exp(log w − log w_max) would underflow."""
    keep = adv != 0
    m = torch.where(keep, log_w, torch.full_like(log_w, -math.inf)).amax(-2, keepdim=True)
    m = torch.where(torch.isfinite(m), m, torch.zeros_like(m))  # no sample with a coefficient
    return (log_w - m).clamp(max=0.0).exp() * adv, m


def scaled_advantage_coefficients(
    returns: torch.Tensor,
    baseline: BaselineLike = 0.0,
    log_weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """The coefficients of :func:`advantage_coefficients` as exp(log_scale) · ĉ, so that weights
    beyond the floating-point range give no NaN (§4.2.1; log space to the end).

    Where the weights cannot overflow (:func:`_may_overflow`), or without weights, ĉ = c and the
    scales are ``None``. Otherwise each block gets a scale per trial and coordinate, the largest
    log-weight among the samples with a non-zero advantage, and ĉ = exp(log w − scale)(R − b).

    Returns:
        ``(c_eta, c_tau, log_scale_eta, log_scale_tau)``: coefficients broadcastable to
        ``[*B, N, d]``; scales broadcastable to ``[*B, 1, d]`` or ``None``.
    """
    a_eta, a_tau = _advantages(returns, baseline)
    if log_weights is None:
        return a_eta, a_tau, None, None
    if not _may_overflow(log_weights):
        w = log_weights.exp()[..., None]
        return w * a_eta, w * a_tau, None, None
    lw = log_weights[..., None]
    c_eta, s_eta = _scale_out(lw, a_eta)
    c_tau, s_tau = _scale_out(lw, a_tau)
    return c_eta, c_tau, s_eta, s_tau


def advantage_coefficients(
    returns: torch.Tensor,
    baseline: BaselineLike = 0.0,
    log_weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample, per-block coefficients wₙ (Rₙ − b) that multiply the scores (§3.3.1, §4.2.2).

    Args:
        returns: ``[*B, N]``.
        baseline: see the module docstring.
        log_weights: log wₙ, ``[*B, N]``, or ``None`` for w ≡ 1. wₙ = exp(log wₙ) is formed
            here, after any truncation or normalisation has been done in log space.

    Returns:
        ``(c_eta, c_tau)``, each broadcastable to ``[*B, N, d]``. A coefficient beyond the
        floating-point range is ±inf; one whose advantage is 0 is 0, whatever its weight
        (the estimators use :func:`scaled_advantage_coefficients`, which keeps such products
        finite until the end).
    """
    c_eta, c_tau, s_eta, s_tau = scaled_advantage_coefficients(returns, baseline, log_weights)
    return unscale(c_eta, s_eta), unscale(c_tau, s_tau)


def optimal_constant_baseline(
    returns: torch.Tensor,
    sq_score_norm: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    leave_one_out: bool = False,
) -> torch.Tensor:
    """b* = Σₙ wₙ² Rₙ qₙ / Σₙ wₙ² qₙ from the squared score norms qₙ (Thm 3.4, Thm 4.2, and
    Peters & Schaal's for REINFORCE): the common form of every optimal constant baseline.

    In log space (logits log qₙ + 2 log wₙ, :func:`weighted_mean_log_space`, whose fallback for a
    zero denominator is the w²-weighted mean, then the plain mean), or leave-one-out
    (:func:`leave_one_out_weighted_mean_log_space`).

    Args:
        returns: ``[*B, N]``; sq_score_norm: qₙ ≥ 0, ``[*B, N]``; log_weights: ``[*B, N]`` or None.

    Returns:
        ``[*B]``, or ``[*B, N]`` with ``leave_one_out=True``.
    """
    logits = sq_score_norm.log()
    if log_weights is not None:
        logits = logits + 2.0 * log_weights
    if leave_one_out:
        return leave_one_out_weighted_mean_log_space(returns, logits)
    return weighted_mean_log_space(returns, logits, None if log_weights is None else 2.0 * log_weights)
