"""IW-PGPE-OB (Thm 4.2) in one pass over the records, without ``[*B, N, d]`` temporaries.

The composition behind :func:`pgpe_rl.estimators.iw_pgpe_ob_gradient` (log-weights, truncation,
the optimal baseline, the gradient) materialises about ten ``[*B, N, d]`` tensors and reads θ
three times. This module computes the same numbers, up to float rounding, reading θ once.

With zₙ = (θₙ − η)/τ and yₙ = zₙ² − 1 (elementwise), the scores are ∇η log p = z/τ and
∇τ log p = y/τ, so with coefficients cₙ = wₙ (Rₙ − b)

    ∇η Ĵ = (1/N) (Σₙ cₙ zₙ) / τ,     ∇τ Ĵ = (1/N) (Σₙ cₙ yₙ) / τ,
    log p(θₙ|ρ) = −½ Σᵢ yₙᵢ − Σᵢ log τᵢ − d (½ + ½ log 2π),
    ‖∇ρ log p(θₙ|ρ)‖² = Σᵢ (yₙᵢ + yₙᵢ² + 1) / τᵢ²      (z² + y² = y + y² + 1).

b* (Thm 4.2) needs every record before any coefficient is known, but the gradient is linear in
b: Σ w (R − b) x = Σ w R x − b Σ w x. So one pass over chunks of records (z and y of a chunk stay
in cache) accumulates the two rows (w R′, w)ᵀ [z | y] per chunk (two small GEMMs) and stores the
per-record scalars log w and ‖f‖²; b* is then the softmax-weighted mean of R with logits
2 log w + log ‖f‖² over all records (as :func:`weighted_mean_log_space`), applied at the end.
Returns are centred, R′ = R − R₀ (the first record's), so that all-equal returns give b = R₀ and
an exactly zero gradient, and so that Σ w R′ x and b′ Σ w x do not cancel a large common offset
of the returns. Records that fit one chunk are done on whole tensors with the coefficients
w (R − b) formed directly (:func:`_whole`), for CPU float32/float64 records as one compiled call
(:func:`pgpe_rl.estimators._fused_numba.whole_pass`, two passes over θ while it is in cache),
which also returns the loss module's diagnostics: at that size each torch op costs more than
the arithmetic.

The pass itself runs as a compiled loop (:mod:`pgpe_rl.estimators._fused_numba`, numba) for
CPU float32/float64 records: it reads each row of θ once and does the row's arithmetic while it
is in L1, 4–6× faster than the torch ops over chunks at d = 10³ (``benchmarks/estimator.py``).
It also returns per-chunk sums from which b* (Σ u R′ / Σ u with u = ‖f‖² w², the softmax above
unnormalised), its largest softmax weight, the ESS and the mean coefficient follow without
another pass over the per-record scalars. The torch ops stay for other devices and dtypes
(``backend``, which chooses for the whole-records form too), and the tests run both.

Log space: each chunk's weights are exp(log w − mₖ) with mₖ its largest log-weight, the chunk
sums are combined with exp(mₖ − m), m the overall largest, and exp(m)/N is applied last, so no
weight is formed outside [0, 1].

One record can hold nearly all of b*'s mass (a stale θ with a huge log w, untruncated): then
b* ≈ R_k, its coefficient w_k (R_k − b*) is a tiny difference times a huge weight, and the
estimate is carried by the other records, whose exp(log w − m) underflow. Where the largest
softmax weight of b* exceeds ½, or the one-pass result is not finite, the coefficients are
formed from the per-record scalars by :func:`robust_ob_coefficients` (centred at R_k, the tiny
difference kept in log space, one scale for all) and applied in a second pass over θ (the same
arrays in the one-chunk case). The result is then finite wherever the estimate is, and ±inf
(never NaN) where it is not.

Validation costs one synchronisation instead of passes over θ: a non-finite θ or η, τ ≤ 0, a
non-finite return or log q each make the sum of the returns, of a = −Σ log τ − d log √(2πe) − log q
and of the untruncated log-weights non-finite (y = z² − 1 ≥ −1, so an infinite z cannot cancel
in Σ y). Where that sum is not finite, or the inputs do not fit the fused path (shapes, dtypes,
autograd), the caller runs the composition instead, which raises its documented error.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import torch

from pgpe_rl.estimators import _fused_numba
from pgpe_rl.estimators.baselines import unscale as _unscale

__all__ = ["fused_iw_pgpe_ob", "fused_applicable", "robust_ob_coefficients", "FusedResult", "DEFAULT_CHUNK_BYTES"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)

# Bytes of one [*B, chunk, d] buffer: 512 KiB (2¹⁷ float32), so the two chunk buffers (z and y)
# stay in a 2 MiB L2 cache while θ streams through. Measured on the 2-core Xeon this was written
# on (float32, d = 10³): 2¹⁶–2¹⁸ elements are within noise; 2¹⁴ and below pay per-chunk overhead.
DEFAULT_CHUNK_BYTES = 1 << 19

# The broadcast ops (θ − η, · 1/τ) vectorise badly over a short last dim: for d < 256 a chunk is
# viewed as [rows/k, k·d] against η and 1/τ tiled k times (~3× faster for those two ops at d = 12).
_TILE_WIDTH = 256

# Above this largest softmax weight of b* one record dominates the baseline and the one-pass
# coefficients (centred at R₀) lose the other records' share; above this log-weight (¼ of the
# dtype's log-range, as baselines._may_overflow) exp(m) times returns and scores may overflow.
# Either way the robust coefficients and a second pass take over.
_DOMINANT = 0.5

# Which form runs the one pass over chunked records where the caller does not say (see
# fused_iw_pgpe_ob): "auto", "torch" or "numba". The tests run every chunked case under both.
BACKEND = "auto"


@functools.cache
def _big_log_weight(dtype: torch.dtype) -> float:
    return 0.25 * math.log(torch.finfo(dtype).max)


class FusedResult(NamedTuple):
    """What one fused pass returns (the first four as :func:`fused_iw_pgpe_ob` always did)."""

    grad_eta: torch.Tensor  # [*B, d]
    grad_tau: torch.Tensor  # [*B, d]
    baseline: torch.Tensor  # b* [*B]
    log_weights: torch.Tensor  # after truncation [*B, N]
    truncated: torch.Tensor | None  # [*B, N] bool; None without truncation or details
    mean_coef: torch.Tensor | None  # 1/N Σₙ wₙ (Rₙ − b*) [*B]; None without details
    finite: bool = True  # False where the estimate itself overflows (±inf, no NaN)
    ess: torch.Tensor | None = None  # (Σ w)² / Σ w² [*B]; None without details
    # from the compiled passes with details only (None elsewhere), for the loss module:
    value: torch.Tensor | None = None  # −Σ τ Ĝτ − 2 c̄ (Σ log τ + d log √(2πe)) [*B]; whole records only
    diagnostics: dict | None = None  # ess, max_log_weight, max_weight, frac_truncated, grad_norm [*B]


def _rowdot(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Σₙ xₙ yₙ over the last dim, as a (batched) matrix product: one pass, no temporary."""
    if x.ndim == 1:
        return torch.dot(x, y)
    return (x.unsqueeze(-2) @ y.unsqueeze(-1)).squeeze(-1).squeeze(-1)


def _ess(w_hat: torch.Tensor) -> torch.Tensor:
    """Kish's (Σ w)²/Σ w² from ŵ = exp(log w − max log w) ∈ (0, 1] (one of them is 1)."""
    return w_hat.sum(-1).square_().div_(_rowdot(w_hat, w_hat))


def robust_ob_coefficients(
    log_w: torch.Tensor, logits: torch.Tensor, returns: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The coefficients wₙ (Rₙ − b*) of IW-PGPE-OB (Thm 4.2) as exp(C) ĉₙ, accurate and finite
    for any finite log-weights.

    b* = Σ sₘ Rₘ with s = softmax(logits) (logits 2 log w + log ‖f‖²). With k the record of the
    largest logit, R′ = R − R_k (exactly 0 at k) and b* − R_k = Σ_{m≠k} sₘ R′ₘ = exp(γ) b̂, where
    b̂ = Σ_{m≠k} exp(ℓₘ − ℓ₂) R′ₘ (ℓ₂ the second-largest logit) and γ = ℓ₂ − logsumexp(ℓ):

        wₙ (Rₙ − b*) = exp(log wₙ) R′ₙ − exp(log wₙ + γ) b̂,

    so the dominant record's coefficient −w_k exp(γ) b̂ is formed in log space, never as a huge
    weight times a rounding error. C is the largest exponent of a non-zero term, so every
    exp(· − C) ≤ 1: ĉ is finite, and exp(C) ĉ overflows only where the coefficient does.

    Args:
        log_w, logits, returns: ``[*B, N]``, finite (log_w may be −inf).

    Returns:
        ``(c_hat [*B, N], log_scale C [*B, 1], baseline b* [*B])``.
    """
    neg_inf = torch.full_like(logits, -math.inf)
    top, k = logits.max(-1, keepdim=True)
    r_k = returns.gather(-1, k)
    rc = returns - r_k
    others = logits.scatter(-1, k, neg_inf[..., :1])
    l2 = others.amax(-1, keepdim=True)
    l2_safe = torch.where(torch.isfinite(l2), l2, torch.zeros_like(l2))
    rho = (others - l2_safe).exp()  # ≤ 1, 0 at k
    b_hat = (rho * rc).sum(-1, keepdim=True)
    gamma = (l2 - top) - torch.log1p((l2 - top).exp() * rho.sum(-1, keepdim=True))  # −inf: no other record
    scale = torch.maximum(
        torch.where(rc != 0, log_w, neg_inf).amax(-1, keepdim=True), log_w.amax(-1, keepdim=True) + gamma
    )
    scale = torch.where(torch.isfinite(scale), scale, torch.zeros_like(scale))
    c_hat = (log_w - scale).clamp(max=0.0).exp() * rc - (log_w + gamma - scale).exp() * b_hat
    baseline = r_k[..., 0] + gamma[..., 0].exp() * b_hat[..., 0]
    return c_hat, scale, baseline


def _all_finite(*xs: torch.Tensor) -> bool:
    return math.isfinite(float(sum(x.sum() for x in xs)))


def fused_applicable(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    sample_log_prob: torch.Tensor,
) -> bool:
    """Whether the inputs fit the fused path: the shapes of ``docs/DESIGN.md``, one floating dtype
    and device, and no autograd through them (the fused path writes into buffers)."""
    tensors = (theta, returns, eta, tau, sample_log_prob)
    if not all(isinstance(t, torch.Tensor) for t in tensors):
        return False
    shape, eta_shape = theta.shape, eta.shape
    if len(shape) < 2 or len(eta_shape) != len(shape) - 1 or tau.shape != eta_shape or shape[-2] == 0:
        return False
    if shape[:-2] != eta_shape[:-1] or shape[-1] != eta_shape[-1]:
        return False
    if returns.shape != shape[:-1] or sample_log_prob.shape != shape[:-1]:
        return False
    dtype, device = theta.dtype, theta.device
    if not dtype.is_floating_point or any(t.dtype is not dtype or t.device != device for t in tensors[1:]):
        return False
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return False
    return True


def fused_iw_pgpe_ob(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    sample_log_prob: torch.Tensor,
    truncation: float | None = None,
    chunk_elements: int | None = None,
    details: bool = False,
    backend: str | None = None,
) -> FusedResult | None:
    """One pass of IW-PGPE-OB (Thm 4.2; truncated, §4.3.3, with ``truncation=c``).

    Inputs must satisfy :func:`fused_applicable`. ``chunk_elements`` is the size of one chunk
    buffer (all trials together); ``None`` means ``DEFAULT_CHUNK_BYTES`` of the dtype. Records
    that fit one chunk are done on whole tensors; more take the one pass. ``backend`` chooses the
    form of either: ``"auto"`` compiled (:mod:`pgpe_rl.estimators._fused_numba`) for CPU float32
    and float64 records and torch ops otherwise, ``"torch"`` torch ops, ``"numba"`` compiled (an
    error where it does not apply); ``None``, the module's ``BACKEND`` (``"auto"``).
    ``details=False`` leaves ``truncated``, ``mean_coef``, ``ess``, ``value`` and ``diagnostics``
    of the result ``None`` (what the loss module needs beyond the estimate; the last two come
    from the compiled whole-records call only).

    Returns:
        :class:`FusedResult` (its first four: ``grad_eta [*B, d], grad_tau [*B, d],
        baseline [*B], log_weights [*B, N]``, the log-weights after truncation), or ``None``
        where an input is not finite, for the caller to run the composition (which raises).
    """
    if truncation is not None and truncation != math.inf and not truncation > 0:
        raise ValueError(f"truncation c must be > 0 (or None for none); got {truncation!r}")
    log_c = None if truncation is None or truncation == math.inf else math.log(truncation)
    if chunk_elements is None:
        chunk_elements = DEFAULT_CHUNK_BYTES // theta.element_size()
    if not chunk_elements >= 1:
        raise ValueError(f"chunk_elements must be ≥ 1; got {chunk_elements!r}")
    backend = BACKEND if backend is None else backend
    if backend not in ("auto", "torch", "numba"):
        raise ValueError(f"backend must be 'auto', 'torch' or 'numba'; got {backend!r}")
    compiled = _fused_numba.available(theta)
    if backend == "numba" and not compiled:
        raise ValueError(f"backend='numba' takes CPU float32/float64 records; got {theta.dtype} on {theta.device}")
    if theta.numel() <= chunk_elements:
        if compiled and backend != "torch" and theta.numel() > 0:  # d = 0: the torch form's empty gradient
            out = _whole_compiled(theta, returns, eta, tau, sample_log_prob, log_c, details)
            if out is not False:
                return out
        return _whole(theta, returns, eta, tau, sample_log_prob, log_c, details)
    return _chunked(theta, returns, eta, tau, sample_log_prob, log_c, chunk_elements, details,
                    compiled and backend != "torch")


def compiled_whole(theta, returns, eta, tau, sample_log_prob, truncation: float | None, rho_arrays=None) -> FusedResult | None:
    """:func:`fused_iw_pgpe_ob` with ``details=True`` for :class:`pgpe_rl.objectives.PGPELoss`,
    as the compiled whole-records call, without the log-weights and the truncation mask (the
    result's ``log_weights`` and ``truncated`` are None; the loss module's diagnostics are in
    ``diagnostics``). Where a record dominates b*, the robust coefficients (:func:`_whole`), as
    there. ``None`` where the call does not apply (the module's backend is ``"torch"``; θ and η
    are not CPU float32/float64; θ is more than one chunk; a record entry requires grad) or an
    input is not finite: the caller then takes the general path. ``rho_arrays``: numpy views
    ``[∏B, d]`` of η and τ (the loss module keeps them between calls), or None.

    The loss module has checked the shapes and the dtype of :func:`fused_applicable` and
    ``truncation`` (> 0 or None) already. They are not checked again: at 10³ records each check
    costs about what the arithmetic of ten records does."""
    if BACKEND == "torch" or not 0 < theta.numel() * theta.element_size() <= DEFAULT_CHUNK_BYTES:
        return None
    if not (_fused_numba.available(theta) and eta.is_cpu):
        return None
    if theta.requires_grad or returns.requires_grad or sample_log_prob.requires_grad:  # as fused_applicable
        return None
    log_c = None if truncation is None or truncation == math.inf else math.log(truncation)
    e, t = (eta, tau) if rho_arrays is None else rho_arrays
    out = _whole_compiled(theta, returns, e, t, sample_log_prob, log_c, True, weights=False)
    if out is False:  # the robust coefficients, as fused_iw_pgpe_ob takes them
        with torch.no_grad():
            return _whole(theta, returns, eta, tau, sample_log_prob, log_c, True)
    return out


def _whole_compiled(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    sample_log_prob: torch.Tensor,
    log_c: float | None,
    details: bool,
    weights: bool = True,
) -> FusedResult | None | bool:
    """:func:`_whole` as one compiled call (:func:`pgpe_rl.estimators._fused_numba.whole_pass`:
    the ~40 torch ops of the whole-tensor form cost more than its arithmetic at this size).
    ``False`` where a record dominates b* or m is large (module docstring): then :func:`_whole`
    takes the robust coefficients; ``None`` where an input is not finite. ``weights=False``
    leaves the result's ``log_weights`` and ``truncated`` None (:func:`compiled_whole`)."""
    ok, m_max, s_max, log_w, truncated, g_eta, g_tau, fields = _fused_numba.whole_pass(
        theta, eta, tau, sample_log_prob, returns, log_c, details, weights)
    if not ok:
        return None
    if m_max > _big_log_weight(theta.dtype) or s_max > _DOMINANT:
        return False
    if not details:
        return FusedResult(g_eta, g_tau, fields["baseline"], log_w, None, None)
    return FusedResult(g_eta, g_tau, fields["baseline"], log_w, truncated, fields["mean_coef"], True, fields["ess"],
                       fields["value"], fields)


def _whole(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    sample_log_prob: torch.Tensor,
    log_c: float | None,
    details: bool,
) -> FusedResult | None:
    """The records fit one chunk: the same arithmetic on whole tensors, with as few ops as it takes
    (at this size the time is per-op overhead), and the coefficients w (R − b) formed directly."""
    if eta.ndim == 1:
        return _whole_single(theta, returns, eta, tau, sample_log_prob, log_c, details)
    n, d = theta.shape[-2:]
    eta = eta.unsqueeze(-2)
    tinv = tau.reciprocal().unsqueeze(-2)  # [*B, 1, d]
    tinv2 = tinv.square()
    z = (theta - eta).mul_(tinv)  # (θ − η)/τ
    y = torch.addcmul(_minus_one(theta.dtype, theta.device), z, z)  # z² − 1
    # log w = −½ Σ y − Σ log τ − d (½ + ½ log 2π) − log q   (NaN where some τ ≤ 0: checked below)
    const = tau.log().sum(-1, keepdim=True).add_(d * (0.5 + _LOG_SQRT_2PI))
    log_w = (y @ torch.ones(d, dtype=theta.dtype, device=theta.device)).mul_(-0.5).sub_(const).sub_(sample_log_prob)
    check = log_w.sum()  # before truncation, which would hide log q = −inf
    truncated = None
    if log_c is not None:
        if details:
            truncated = log_w > log_c
        log_w.clamp_(max=log_c)
    # ‖f‖² = Σ (y + y² + 1)/τ²
    sq_norm = (torch.addcmul(y, y, y) @ tinv2.transpose(-1, -2)).squeeze(-1).add_(tinv2.sum(-1))
    # Thm 4.2, as weighted_mean_log_space around R₀ (its fallback cannot arise: see _chunked)
    r_centred = returns - returns[..., :1]
    logits = sq_norm.log_().add_(log_w, alpha=2.0)
    s = torch.softmax(logits, -1)
    b_centred = (s * r_centred).sum(-1, keepdim=True)  # NaN or ±inf where a return is not finite
    m = log_w.amax(-1, keepdim=True)
    ok_in, m_max, s_max = torch.stack((check + b_centred.sum(), m.amax(), s.amax())).tolist()
    if not math.isfinite(ok_in):
        return None
    if m_max > _big_log_weight(theta.dtype) or s_max > _DOMINANT:  # module docstring
        c_hat, scale, b = robust_ob_coefficients(log_w, logits, returns)
        scale = scale - math.log(n)
        c_hat = c_hat.unsqueeze(-2)
        g_eta = _unscale((c_hat @ z).mul_(tinv).squeeze(-2), scale)
        g_tau = _unscale((c_hat @ y).mul_(tinv).squeeze(-2), scale)
        mean_coef = _unscale(c_hat.sum(-1), scale).squeeze(-1)
        finite = _all_finite(g_eta, g_tau, mean_coef)
        if not details:
            return FusedResult(g_eta, g_tau, b, log_w, None, None, finite)
        return FusedResult(g_eta, g_tau, b, log_w, truncated, mean_coef, finite, _ess((log_w - m).exp_()))
    # w (R − b)/N, as exp(log w − m) (R − b) exp(m)/N
    w_hat = (log_w - m).exp_()
    ess = _ess(w_hat) if details else None
    coef = w_hat.mul_(r_centred - b_centred).mul_(torch.exp(m - math.log(n))).unsqueeze(-2)
    g_eta = (coef @ z).mul_(tinv).squeeze(-2)
    g_tau = (coef @ y).mul_(tinv).squeeze(-2)
    mean_coef = coef.sum(-1).squeeze(-1) if details else None
    return FusedResult(g_eta, g_tau, b_centred.squeeze(-1) + returns[..., 0], log_w, truncated, mean_coef, True, ess)


def _whole_single(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    sample_log_prob: torch.Tensor,
    log_c: float | None,
    details: bool,
) -> FusedResult | None:
    """:func:`_whole` for one trial (*B = ()), with the matrix-vector ops of 1-D vectors."""
    n, d = theta.shape
    dt, dev = theta.dtype, theta.device
    tinv = tau.reciprocal()
    tinv2 = tinv.square()
    z = (theta - eta).mul_(tinv)
    y = torch.addcmul(_minus_one(dt, dev), z, z)
    a = torch.sub(tau.log().sum().add_(d * (0.5 + _LOG_SQRT_2PI)).neg_(), sample_log_prob)
    log_w = torch.addmv(a, y, torch.full((d,), -0.5, dtype=dt, device=dev))
    check = log_w.sum()
    truncated = None
    if log_c is not None:
        if details:
            truncated = log_w > log_c
        log_w.clamp_(max=log_c)
    sq_norm = torch.addcmul(y, y, y).mv(tinv2).add_(tinv2.sum())
    r_centred = returns - returns[0]
    logits = sq_norm.log_().add_(log_w, alpha=2.0)
    s = torch.softmax(logits, 0)
    b_centred = s.dot(r_centred)
    m = log_w.max()
    ok_in, m_max, s_max = torch.stack((check + b_centred, m, s.max())).tolist()
    if not math.isfinite(ok_in):
        return None
    if m_max > _big_log_weight(dt) or s_max > _DOMINANT:
        c_hat, scale, b = robust_ob_coefficients(log_w[None], logits[None], returns[None])
        scale = scale[0] - math.log(n)
        g_eta = _unscale((c_hat[0] @ z).mul_(tinv), scale)
        g_tau = _unscale((c_hat[0] @ y).mul_(tinv), scale)
        mean_coef = _unscale(c_hat[0].sum(), scale[0])
        finite = _all_finite(g_eta, g_tau, mean_coef)
        if not details:
            return FusedResult(g_eta, g_tau, b[0], log_w, None, None, finite)
        return FusedResult(g_eta, g_tau, b[0], log_w, truncated, mean_coef, finite, _ess((log_w - m).exp_()))
    w_hat = (log_w - m).exp_()
    ess = _ess(w_hat) if details else None
    coef = w_hat.mul_(r_centred - b_centred).mul_(torch.exp(m - math.log(n)))
    g_eta = (coef @ z).mul_(tinv)
    g_tau = (coef @ y).mul_(tinv)
    return FusedResult(g_eta, g_tau, b_centred + returns[0], log_w, truncated, coef.sum() if details else None, True, ess)


def _chunks(th: torch.Tensor, rows: int, k: int, eta, tinv, eta_t, tinv_t, bufs):
    """Yield (first row, z, y) for each chunk of ``rows`` records: z = (θ − η)/τ (the difference
    first, as in the composition: no cancellation when |η| ≫ τ) and y = z² − 1, in ``bufs``."""
    nb, n, d = th.shape
    z_buf, y_buf = bufs
    minus_one = _minus_one(th.dtype, th.device)
    for s in range(0, n, rows):
        src = th[:, s : s + rows]
        c = src.shape[1]
        if c == rows:
            z, y = z_buf, y_buf
        else:  # the last, shorter chunk: fresh contiguous buffers (the flat views need them)
            z = torch.empty(nb, c, d, dtype=th.dtype, device=th.device)
            y = torch.empty(nb, c, d, dtype=th.dtype, device=th.device)
        main = c - c % k
        if k > 1 and main:
            zt = z[:, :main].view(nb, main // k, k * d)
            torch.sub(src[:, :main].reshape(nb, main // k, k * d), eta_t, out=zt)
            zt.mul_(tinv_t)
        if k == 1:
            torch.sub(src, eta, out=z)
            z.mul_(tinv)
        elif main < c:
            torch.sub(src[:, main:], eta, out=z[:, main:])
            z[:, main:].mul_(tinv)
        torch.addcmul(minus_one, z, z, out=y)  # y = z² − 1
        yield s, z, y


def _chunked(
    theta: torch.Tensor,
    returns: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    sample_log_prob: torch.Tensor,
    log_c: float | None,
    chunk_elements: int,
    details: bool,
    compiled: bool = False,
) -> FusedResult | None:
    """One pass over chunks of records, as in the module docstring; with ``compiled`` the pass
    is :func:`pgpe_rl.estimators._fused_numba.chunk_pass` (its chunks are its own, of
    ``CHUNK_ROWS`` rows per trial), otherwise torch ops over chunks of ``chunk_elements``."""
    batch, (n, d) = eta.shape[:-1], theta.shape[-2:]
    dt, dev = theta.dtype, theta.device
    th = theta.reshape(-1, n, d)
    nb = th.shape[0]
    if th.stride(-1) != 1 or th.stride(-2) != d:
        th = th.contiguous()
    r = returns.reshape(nb, n)
    eta = eta.reshape(nb, 1, d)
    tau = tau.reshape(nb, 1, d)
    tinv = tau.reciprocal()
    tinv2 = tinv.square()
    # log w = a − ½ Σᵢ y with a = −Σ log τ − d (½ + ½ log 2π) − log q; Σ log τ is NaN or −inf
    # where some τ ≤ 0, which the final check catches (the compiled pass forms a and R′ itself)
    c_log = tau.log().sum(-1).add_(d * (0.5 + _LOG_SQRT_2PI))  # [nb, 1]
    log_q = sample_log_prob.reshape(nb, n)
    a = r_centred = None
    if not compiled:
        a = torch.sub(c_log.neg(), log_q)
        r_centred = r - r[:, :1]

    rows = max(1, chunk_elements // (nb * d))
    # tile short rows (see _TILE_WIDTH) only where the chunks are long enough to gain from it
    k = -(-_TILE_WIDTH // d) if d < _TILE_WIDTH and min(rows, n) >= 8 * -(-_TILE_WIDTH // d) else 1
    rows = min(max(k, rows - rows % k), n)
    n_chunks = -(-n // rows)
    eta_t = tinv_t = None
    if k > 1:
        eta_t = eta.expand(nb, k, d).reshape(nb, 1, k * d)
        tinv_t = tinv.expand(nb, k, d).reshape(nb, 1, k * d)
    single = nb == 1
    ones_d = torch.ones(d, dtype=dt, device=dev)
    sq_norm = torch.empty(nb, n, dtype=dt, device=dev)
    log_w = torch.empty(nb, n, dtype=dt, device=dev)
    truncated = None if log_c is None or not details else torch.empty(nb, n, dtype=torch.bool, device=dev)
    bufs = (torch.empty(nb, rows, d, dtype=dt, device=dev), torch.empty(nb, rows, d, dtype=dt, device=dev))
    logits = stats = None
    if compiled:  # the pass and the per-chunk sums behind b*, the ESS and the mean coefficient
        chunk_max, acc, stats = _fused_numba.chunk_pass(th, eta[:, 0], tinv[:, 0], tinv2[:, 0], c_log[:, 0], log_q, r,
                                                        log_c, log_w, sq_norm, truncated)
    else:
        sum_y = torch.empty(nb, n, dtype=dt, device=dev)
        chunk_max = torch.empty(n_chunks, nb, 1, dtype=dt, device=dev)
        # acc[j, t] = [Σ ŵR′ z | Σ ŵR′ y ; Σ ŵ z | Σ ŵ y] over chunk j of trial t (ŵ, R′ below)
        acc = torch.empty(n_chunks, nb, 2, 2 * d, dtype=dt, device=dev)
        v_buf = torch.empty(nb, 2, rows, dtype=dt, device=dev)
        for j, (s, z, y) in enumerate(_chunks(th, rows, k, eta, tinv, eta_t, tinv_t, bufs)):
            c = z.shape[1]
            sl = slice(s, s + c)
            v = v_buf if c == rows else torch.empty(nb, 2, c, dtype=dt, device=dev)
            sy_j, lw_j, sq_j, m_j, acc_j = sum_y[:, sl], log_w[:, sl], sq_norm[:, sl], chunk_max[j], acc[j]
            y_flat = y.view(nb * c, d)
            if single:
                torch.mv(y_flat, ones_d, out=sy_j[0])
            else:
                sy_j.copy_(torch.mv(y_flat, ones_d).view(nb, c))
            torch.add(a[:, sl], sy_j, alpha=-0.5, out=lw_j)
            if log_c is not None:
                if truncated is not None:
                    torch.gt(lw_j, log_c, out=truncated[:, sl])
                lw_j.clamp_(max=log_c)
            torch.amax(lw_j, -1, keepdim=True, out=m_j)
            r_w, w = v.unbind(1)
            torch.sub(lw_j, m_j, out=w).exp_()  # ŵ = exp(log w − mⱼ) ∈ [0, 1]
            torch.mul(w, r_centred[:, sl], out=r_w)  # ŵ R′, R′ = R − R₀
            torch.bmm(v, z, out=acc_j[:, :, :d])
            torch.bmm(v, y, out=acc_j[:, :, d:])
            y.addcmul_(y, y)  # y + y², for ‖f‖² = Σ (y + y² + 1)/τ²
            if single:
                torch.mv(y_flat, tinv2.view(d), out=sq_j[0])
            else:
                y.mul_(tinv2)
                sq_j.copy_(torch.mv(y_flat, ones_d).view(nb, c))
    m_all = chunk_max.amax(0)  # [nb, 1]
    f = torch.exp(chunk_max - m_all)  # exp(mⱼ − m): [n_chunks, nb, 1]
    sums = (acc * f.unsqueeze(-1)).sum(0)  # [nb, 2, 2d]
    w_stats = None
    if stats is not None:
        f2 = f.square()
        s_w, s_w2, s_wr = ((stats[..., k : k + 1] * fk).sum(0) for k, fk in ((0, f), (1, f2), (2, f)))  # [nb, 1]
        s_u, s_ur = ((stats[..., k : k + 1] * f2).sum(0) for k in (3, 4))
        # Thm 4.2: b* − R₀ = Σ u R′ / Σ u, u = ‖f‖² w² (the softmax weights of the torch form)
        b_centred = s_ur / s_u
        s_top = (stats[..., 5:6] * f2).amax(0) / s_u
        w_stats = (s_w[:, 0], s_w2[:, 0], s_wr[:, 0])
        n_truncated = stats[..., 6].sum(0)  # [nb]
        # every bad input makes the untruncated log-weights' sum or b* non-finite (module docstring)
        check = stats[..., 7].sum() + b_centred.sum()
    else:
        sq_norm.add_(tinv2.sum(-1))
        # Thm 4.2: b* = Σ R w² ‖f‖² / Σ w² ‖f‖² as the softmax-weighted mean of R around R₀ (as
        # weighted_mean_log_space; its all −inf fallback cannot arise here: finite inputs give finite
        # log w and ‖f‖² ≥ ¾ Σ 1/τ² > 0, and anything else fails the final check)
        logits = torch.add(sq_norm.log_(), log_w, alpha=2.0)
        s = torch.softmax(logits, -1)
        s_top = s.amax(-1, keepdim=True)
        b_centred = (s * r_centred).sum(-1, keepdim=True)  # b − R₀, [nb, 1]
        # every bad input makes this non-finite (module docstring); a holds log q before truncation
        check = log_w.sum() + a.sum() + b_centred.sum()
    ok_in, m_max, s_max = torch.stack((check, m_all.amax(), s_top.amax())).tolist()
    if not math.isfinite(ok_in):
        return None
    finite, mean_coef, ess = True, None, None
    if details and w_stats is not None:
        ess = w_stats[0].square() / w_stats[1]  # (Σ ŵ)² / Σ ŵ²
    elif details:
        w_hat = (log_w - m_all).exp_()
        ess = _ess(w_hat)
    if m_max <= _big_log_weight(dt) and s_max <= _DOMINANT:
        g = torch.addcmul(sums[:, 0], b_centred, sums[:, 1], value=-1.0)
        scale = m_all - math.log(n)
        g.mul_(torch.exp(scale))
        g_eta = g[:, :d] * tinv[:, 0]
        g_tau = g[:, d:] * tinv[:, 0]
        b = b_centred[:, 0] + r[:, 0]
        if details:  # 1/N Σ w (R − b) = exp(m)/N (Σ ŵ R′ − b′ Σ ŵ), from the per-record scalars
            s_wr, s_w = (w_stats[2], w_stats[0]) if w_stats is not None else (_rowdot(w_hat, r_centred), w_hat.sum(-1))
            mean_coef = torch.addcmul(s_wr, b_centred[:, 0], s_w, value=-1.0)
            mean_coef.mul_(torch.exp(scale[:, 0]))
    else:  # a dominant record (module docstring): robust coefficients, a second pass over θ
        if logits is None:  # the compiled pass leaves ‖f‖² whole
            logits = torch.add(sq_norm.log(), log_w, alpha=2.0)
        c_hat, scale, b = robust_ob_coefficients(log_w, logits, r)
        scale = scale - math.log(n)
        g = torch.zeros(nb, 1, 2 * d, dtype=dt, device=dev)
        for s0, z, y in _chunks(th, rows, k, eta, tinv, eta_t, tinv_t, bufs):
            cj = c_hat[:, None, s0 : s0 + z.shape[1]]
            g[..., :d].baddbmm_(cj, z)
            g[..., d:].baddbmm_(cj, y)
        g = g[:, 0]
        g_eta = _unscale(g[:, :d] * tinv[:, 0], scale)
        g_tau = _unscale(g[:, d:] * tinv[:, 0], scale)
        mean_coef = _unscale(c_hat.sum(-1, keepdim=True), scale)[:, 0]
        finite = _all_finite(g_eta, g_tau, mean_coef)
        mean_coef = mean_coef if details else None
    g_eta, g_tau = g_eta.reshape(*batch, d), g_tau.reshape(*batch, d)
    diagnostics = None
    if details and stats is not None:  # the loss module's, from the pass's per-chunk outputs
        max_lw = m_all.reshape(batch)
        diagnostics = {"ess": ess.reshape(batch), "max_log_weight": max_lw, "max_weight": max_lw.exp(),
                       "frac_truncated": n_truncated.reshape(batch) / n,
                       "grad_norm": torch.linalg.vector_norm(torch.cat((g_eta, g_tau), -1), dim=-1)}
    return FusedResult(
        g_eta, g_tau, b.reshape(batch), log_w.reshape(*batch, n),
        None if truncated is None else truncated.reshape(*batch, n),
        None if mean_coef is None else mean_coef.reshape(batch), finite,
        None if ess is None else ess.reshape(batch), None, diagnostics,
    )


_MINUS_ONE: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}


def _minus_one(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """A cached 0-dim −1 (addcmul takes its input as a tensor; building one costs ~5 µs)."""
    key = (dtype, device)
    t = _MINUS_ONE.get(key)
    if t is None:
        t = _MINUS_ONE[key] = torch.tensor(-1.0, dtype=dtype, device=device)
    return t
