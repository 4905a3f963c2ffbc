"""The PGPE family as a TorchRL ``LossModule``: a thin shell over :mod:`pgpe_rl.estimators`."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from pgpe_rl.distributions import GaussianHyperPolicy
from pgpe_rl.estimators import (
    RhoGradient,
    centered_ranks,
    log_importance_weights,
    mixture_log_prob,
    natural_gradient_scale,
    pgpe_optimal_baseline,
    pgpe_optimal_baseline_blockwise,
    pgpe_optimal_baseline_per_coordinate,
    score_surrogate,
    symmetric_coefficients,
    symmetric_optimal_baseline,
    symmetric_split,
)
from pgpe_rl.estimators import _fused_numba
from pgpe_rl.estimators._checks import check_inputs
from pgpe_rl.estimators._fused import compiled_whole, fused_applicable, fused_iw_pgpe_ob
from pgpe_rl.estimators.baselines import scaled_advantage_coefficients, unscale
from pgpe_rl.estimators.importance import _FUSED_MIN_ELEMENTS, max_ess_window
from pgpe_rl.objectives._common import SampleReuseLoss, check_record_batch, newest_iteration, read_entry, read_per_record

__all__ = ["PGPELoss", "EstimatorSurrogate", "PGPEEstimate"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class PGPEEstimate(NamedTuple):
    """One estimate with what the loss and its diagnostics need (no gradient; ``[*B, ...]``).

    ``grad`` is the estimate Ĝ (natural-scaled where asked); ``mean_coef_eta``/``_tau`` are
    1/N Σₙ c_{n,i} per coordinate of each block (``[*B, d]``, or ``[*B]`` where one value holds
    for every coordinate, as with the fused kernel's scalar coefficients) and ``value`` the
    surrogate S at ρ (per trial; S = exp(value_log_scale) · value where the weights overflow),
    from which :class:`EstimatorSurrogate` forms S(ρ′) for every ρ′ (see there).
    """

    grad: RhoGradient
    mean_coef_eta: torch.Tensor
    mean_coef_tau: torch.Tensor
    value: torch.Tensor
    baseline: object
    log_weights: torch.Tensor | None
    truncated: torch.Tensor | None
    n_used: int
    ess: torch.Tensor | None = None
    value_log_scale: torch.Tensor | None = None  # S = exp(this) · value where S overflows; [*B]
    # the output's ess, max_log_weight, max_weight, frac_truncated and grad_norm [*B] where the
    # estimator computed them already (the compiled forms of the fused kernel)
    diagnostics: dict | None = None


class EstimatorSurrogate(torch.autograd.Function):
    """−Σ_trials S(ρ′) with S the surrogate of :func:`pgpe_rl.estimators.score_surrogate` whose
    coefficients c were estimated at ρ = (η₀, τ₀); its backward is the estimate, not a second
    pass over the records.

    With coefficients frozen, S is a quadratic in η′ and a function of τ′ given by a few sums
    per coordinate (δ = η′ − η₀, c̄ = 1/N Σₙ c_{n,i}, and Σₙ c^τ (z² − 1) = N τ₀ Ĝτ):

        S(ρ′) = S(ρ) + Σᵢ [δ Ĝη − δ² c̄^η / (2τ₀²)]
                     + Σᵢ [(τ₀ Ĝτ + c̄^τ)/2 · (1 − τ₀²/τ′²) − c̄^τ log(τ′/τ₀)],

        ∇η′ S = Ĝη − δ c̄^η/τ₀²,   ∇τ′ S = Ĝτ (τ₀/τ′)³ + c̄^τ (τ₀² − τ′²)/τ′³,

    which at ρ′ = ρ are exactly (Ĝη, Ĝτ). The loss module passes ρ′ = ρ itself (η₀, τ₀ are its
    detached views), so the value is S(ρ) and the backward returns −Ĝ bit for bit; other ρ′
    (``torch.autograd.gradcheck``) take the formulas.

    ``apply(eta, tau, eta0, tau0, estimate)`` with ``estimate`` a :class:`PGPEEstimate` at
    (eta0, tau0).
    """

    @staticmethod
    def forward(ctx, eta, tau, eta0, tau0, estimate):
        g, value = estimate.grad, estimate.value
        ctx.same = eta0 is None or (_same_tensor(eta, eta0) and _same_tensor(tau, tau0))
        ctx.estimate = estimate
        if ctx.same:
            scale = estimate.value_log_scale
            if scale is None:
                return value.neg() if value.ndim == 0 else value.sum().neg_()
            top = scale.amax()  # trials on one scale: ±inf, never +inf − inf
            return -unscale((value * (scale - top).exp()).sum(), top)
        if estimate.value_log_scale is not None:
            value = unscale(value, estimate.value_log_scale)
        c_eta, c_tau = _per_coordinate(estimate.mean_coef_eta, g.eta), _per_coordinate(estimate.mean_coef_tau, g.tau)
        ctx.save_for_backward(eta, tau, eta0, tau0)
        delta = eta - eta0
        s_eta = delta * g.eta - delta.square() * c_eta / (2.0 * tau0.square())
        s_tau = 0.5 * (tau0 * g.tau + c_tau) * (1.0 - (tau0 / tau).square()) - c_tau * (tau / tau0).log()
        return -(value.sum() + s_eta.sum() + s_tau.sum())

    @staticmethod
    def backward(ctx, grad_output):
        g = ctx.estimate.grad
        if ctx.same:
            neg = grad_output.neg()
            return g.eta * neg, g.tau * neg, None, None, None
        c_eta, c_tau = _per_coordinate(ctx.estimate.mean_coef_eta, g.eta), _per_coordinate(ctx.estimate.mean_coef_tau, g.tau)
        eta, tau, eta0, tau0 = ctx.saved_tensors
        delta = eta - eta0
        d_eta = torch.where(delta == 0, g.eta, g.eta - delta * c_eta / tau0.square())
        d_tau = torch.where(tau == tau0, g.tau, g.tau * (tau0 / tau) ** 3 + c_tau * (tau0.square() - tau.square()) / tau**3)
        return -grad_output * d_eta, -grad_output * d_tau, None, None, None


def _per_coordinate(c: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """c̄ [*B, d], or [*B] (one for every coordinate) as [*B, 1], to broadcast against ``like``."""
    return c.unsqueeze(-1) if c.ndim < like.ndim else c


def _same_tensor(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Whether b is a view of a's memory with the same layout (ρ and its detached self)."""
    return a.data_ptr() == b.data_ptr() and a.shape == b.shape and a.stride() == b.stride() and a.dtype == b.dtype

Baseline = Literal["none", "moving", "optimal", "optimal_per_coordinate"]
Weighting = Literal["none", "naive", "importance"]
Proposal = Literal["sampler", "mixture"]
ReuseWindow = Literal["fixed", "max_ess"]
Shaping = Literal["none", "centered_rank"]


class PGPELoss(SampleReuseLoss):
    """Loss whose gradient with respect to ρ = (η, τ) is minus a PGPE gradient estimate.

    The method rows of ``../shared/EXPERIMENTS.md`` are option combinations:

    ============================  ==========================================================
    PGPE / -MB / -OB              ``baseline="none" | "moving" | "optimal"``
    PGPE-MB-SyS / PGPE-OB-SyS     the same with ``symmetric=True`` (§3.4.1)
    NIW-PGPE(-OB)                 ``weighting="naive"`` (reuse without weights, §4.2.1)
    IW-PGPE / IW-PGPE-OB          ``weighting="importance"``, ``baseline="none" | "optimal"``
    Truncated IW-PGPE-OB          ``weighting="importance", truncation=2.0`` and a store
                                  window of 5 iterations (§4.3.3)
    ============================  ==========================================================

    Input: a TensorDict of records with batch ``[*B, n]`` (``*B`` = the hyper-policy's trial
    dims) holding θ, the return, and for ``weighting="importance"`` the log-density of θ under
    the ρ′ that drew it (key names in :class:`_AcceptedKeys`, defaults in ``docs/DESIGN.md``).
    With ``weighting="none"`` only the records of the newest iteration are used (when an
    ``iteration`` entry is present), so the caller may pass a whole store window.

    Output: ``loss_pgpe`` = −Σ_trials S, where the surrogate
    S = 1/n Σₙ Σᵢ (c^η_{n,i} log p(θₙᵢ|ηᵢ, sg τᵢ) + c^τ_{n,i} log p(θₙᵢ|sg ηᵢ, τᵢ)) has the
    coefficients c = w (R − b) computed by the estimators without gradient, so that
    −∇ρ loss_pgpe is exactly the estimator (b and w are constants of the estimator, Thm 3.4 /
    4.2). Also the diagnostics ``baseline``, ``ess``, ``max_log_weight``, ``max_weight``,
    ``frac_truncated``, ``grad_norm`` (each ``[*B]``) and ``n_records``.

    The estimate is computed once per call (:meth:`estimate`), and the loss is an
    :class:`EstimatorSurrogate` whose backward is that estimate. IW-PGPE-OB and its truncated
    form (``weighting="importance", baseline="optimal"``, without ``symmetric``,
    ``leave_one_out`` or ``self_normalize``) from n·d ≥ 4096 records × dims per trial take the
    fused one-pass kernel (:mod:`pgpe_rl.estimators._fused`, as
    :func:`pgpe_rl.estimators.iw_pgpe_ob_gradient` with ``method="auto"``); every other option
    combination, and smaller problems, take the composition: the coefficients from the
    estimator functions and autograd through :func:`pgpe_rl.estimators.score_surrogate` (one
    pass, forward and backward). Weights beyond the floating-point range give no NaN (log
    space to the end: :func:`pgpe_rl.estimators.scaled_advantage_coefficients`).

    Args:
        hyper_policy: holds η and τ as parameters.
        baseline: ``"none"`` (Eq. 2.4), ``"moving"`` (§3.3.1; on-policy only),
            ``"optimal"`` (Thm 3.4 / Thm 4.2), ``"optimal_per_coordinate"`` (one optimal
            constant per coordinate of ρ).
        symmetric: symmetric sampling (§3.4.1). The records of an iteration must be laid out as
            ``[θ⁺₁ … θ⁺_P, θ⁻₁ … θ⁻_P]``. With reuse (``weighting`` ≠ ``"none"``) the per-sample
            form is used with one optimal baseline per block (our extension: on symmetric samples
            drawn from ρ it equals the thesis' SyS estimator).
        weighting: ``"none"`` (on-policy), ``"naive"`` (NIW: w ≡ 1 on all records) or
            ``"importance"`` (w = p(θ|ρ)/p(θ|ρ′), §4.2.1).
        truncation: c of w ← min{w, c} (importance only); ``None`` for none.
        self_normalize: self-normalised weights (importance only; not in the thesis).
        xi: ξ of the moving average (the thesis gives none; 0.1 as in Sehnke et al.).
        leave_one_out: estimate the optimal baseline of sample n from the other samples, which
            removes the O(1/N) bias of the thesis' plug-in estimate (not in the thesis).
        shaping: ``"centered_rank"`` replaces the returns of the records used by their centered
            ranks before anything else (not in the thesis; see :mod:`pgpe_rl.estimators.shaping`
            for what the baseline then means).
        natural: multiply the estimate by the inverse Fisher of p(θ|ρ), (τ², τ²/2) per coordinate
            (not in the thesis; :func:`pgpe_rl.estimators.natural_gradient_scale`).
        proposal: the density each record is weighed against (importance only): ``"sampler"``,
            its own ρ′ (§4.2.1, the recorded ``sample_log_prob``), or ``"mixture"``, the window's
            mixture of samplers (the balance heuristic of multiple importance sampling; not in the
            thesis: :func:`pgpe_rl.estimators.mixture_log_prob`, from the records'
            ``sampler_eta``/``sampler_tau``, grouped by ``iteration``).
        reuse_window: ``"fixed"``: every record passed in is used (the store's window, the
            thesis); ``"max_ess"``: per trial, only the records of the newest K iterations, K
            maximising the ESS of their (truncated) weights at ρ
            (:func:`pgpe_rl.estimators.max_ess_window`, from the records' ``iteration``); the
            estimate is then the one on those records, 1/n_K Σ over them (not in the thesis).
            For IW-PGPE(-OB) with ``proposal="sampler"``, without ``symmetric``,
            ``self_normalize`` or ``leave_one_out``; it takes the composition, not the fused
            kernel: the dropped records enter as log w = −inf and the kept ones' weights carry
            the factor N/n_K, which leaves b* unchanged (it is invariant to a common factor).
            The diagnostics ``ess``, ``max_log_weight`` and ``frac_truncated`` are then those
            of the kept records; ``n_records`` counts the records passed in.

    The moving-average state (one value per trial) is the buffer ``moving_baseline``; each
    forward call is one update of it.
    """

    @dataclass
    class _AcceptedKeys:
        """Record keys read by the loss (see ``docs/DESIGN.md``)."""

        theta: NestedKey = "theta"
        returns: NestedKey = "return"
        sample_log_prob: NestedKey = "sample_log_prob"
        iteration: NestedKey = "iteration"
        sampler_eta: NestedKey = "sampler_eta"
        sampler_tau: NestedKey = "sampler_tau"

    default_keys = _AcceptedKeys
    out_keys = ["loss_pgpe", "baseline", "ess", "max_log_weight", "max_weight", "frac_truncated", "grad_norm", "n_records"]
    _BASELINES = ("none", "moving", "optimal", "optimal_per_coordinate")
    _LOSS_KEY = "loss_pgpe"

    def __init__(
        self,
        hyper_policy: GaussianHyperPolicy,
        *,
        baseline: Baseline = "optimal",
        symmetric: bool = False,
        weighting: Weighting = "none",
        truncation: float | None = None,
        self_normalize: bool = False,
        xi: float = 0.1,
        leave_one_out: bool = False,
        shaping: Shaping = "none",
        natural: bool = False,
        proposal: Proposal = "sampler",
        reuse_window: ReuseWindow = "fixed",
    ) -> None:
        if shaping not in ("none", "centered_rank"):
            raise ValueError(f"shaping must be 'none' or 'centered_rank'; got {shaping!r}")
        if proposal not in ("sampler", "mixture"):
            raise ValueError(f"proposal must be 'sampler' or 'mixture'; got {proposal!r}")
        if proposal == "mixture" and weighting != "importance":
            raise ValueError(f"proposal='mixture' weighs records by importance: it needs weighting='importance', not {weighting!r}")
        if reuse_window not in ("fixed", "max_ess"):
            raise ValueError(f"reuse_window must be 'fixed' or 'max_ess'; got {reuse_window!r}")
        if reuse_window == "max_ess":
            unsupported = {"weighting='importance'": weighting == "importance", "proposal='sampler'": proposal == "sampler",
                           "baseline 'optimal' or 'none'": baseline in ("optimal", "none"), "symmetric=False": not symmetric,
                           "self_normalize=False": not self_normalize, "leave_one_out=False": not leave_one_out,
                           "shaping='none'": shaping == "none"}
            missing = [k for k, ok in unsupported.items() if not ok]
            if missing:
                raise ValueError(f"reuse_window='max_ess' needs {', '.join(missing)}")
        super().__init__(
            hyper_policy.batch_shape, hyper_policy.eta, baseline=baseline, weighting=weighting, truncation=truncation,
            self_normalize=self_normalize, xi=xi, leave_one_out=leave_one_out,
        )
        self.hyper_policy = hyper_policy
        self.symmetric = bool(symmetric)
        self.shaping = shaping
        self.natural = bool(natural)
        self.proposal = proposal
        self.reuse_window = reuse_window
        self._rho_views = None  # (η, τ detached, their numpy views): _detached

    def __getstate__(self) -> dict:
        """Pickled (``torch.save``, ``copy.deepcopy``, a worker) without the cached views of ρ: the
        numpy arrays would come back as copies apart from the parameters' memory while the detached
        tensors still share it, and the compiled pass would go on reading the ρ of the save
        (before session 41 a ``torch.load``-ed loss estimated at a frozen ρ)."""
        state = super().__getstate__().copy()
        state["_rho_views"] = None
        return state

    def _record_keys(self) -> list:
        keys = [self.tensor_keys.theta, self.tensor_keys.returns]
        if self.weighting == "importance":
            if self.proposal == "mixture":
                keys += [self.tensor_keys.sampler_eta, self.tensor_keys.sampler_tau]
            else:
                keys.append(self.tensor_keys.sample_log_prob)
        if self.reuse_window == "max_ess" or self.weighting == "none":
            # weighting="none" reads it, where present, to keep the newest iteration's records only:
            # without it records.select(*in_keys) turned PGPE-OB into NIW-PGPE-OB (session 41)
            keys.append(self.tensor_keys.iteration)
        return keys

    def _mixture_log_prob(self, td: TensorDictBase, theta: torch.Tensor, batch: torch.Size) -> torch.Tensor:
        keys, d = self.tensor_keys, theta.shape[-1]
        s_eta = read_per_record(td, keys.sampler_eta, batch, (d,), "sampler_eta", theta.dtype)
        s_tau = read_per_record(td, keys.sampler_tau, batch, (d,), "sampler_tau", theta.dtype)
        groups = None
        it = td.get(keys.iteration, None)
        if it is not None:
            flat = it.reshape(-1, theta.shape[-2])
            if bool((flat == flat[:1]).all()):
                groups = flat[0]
        return mixture_log_prob(theta, s_eta, s_tau, groups)

    # -- the estimator, without gradient -------------------------------------------------
    def _scaled_coefficients(self, theta, returns, log_q, eta, tau, iteration=None):
        """The coefficients as exp(scale) ĉ (:func:`scaled_advantage_coefficients`); with
        ``iteration`` (``reuse_window="max_ess"``) on the max-ESS window of each trial."""
        kind = self.baseline_type
        if self.symmetric and self.weighting == "none":
            plus, r_plus, r_minus = symmetric_split(theta, returns, eta, tau)
            r_bar = 0.5 * (r_plus + r_minus)
            if kind == "none":
                b = 0.0
            elif kind == "moving":
                b = self._moving(r_bar)
            else:
                b = symmetric_optimal_baseline(
                    theta, returns, eta, tau, per_coordinate=kind == "optimal_per_coordinate", leave_one_out=self.leave_one_out
                )
            c_eta, c_tau = symmetric_coefficients(r_plus, r_minus, b)
            return plus, c_eta, c_tau, None, None, b, None, None
        if kind in ("none", "moving"):  # no estimator below checks its inputs (the optimal baselines' do)
            check_inputs(theta, returns, eta, tau)
        log_w = truncated = None
        log_w_est = None  # the log-weights the estimate uses, where they differ from log_w
        if self.weighting == "importance":
            log_w, truncated = self._post_process(log_importance_weights(theta, eta, tau, log_q))
            if iteration is not None:
                keep = max_ess_window(log_w, iteration)
                log_w = log_w.masked_fill(~keep, -math.inf)
                if truncated is not None:
                    truncated = truncated & keep
                # the kept weights × N/n_K: (1/N) Σ over the window is then 1/n_K Σ over the kept
                n_keep = keep.sum(-1, keepdim=True).to(log_w.dtype)
                log_w_est = log_w + (math.log(log_w.shape[-1]) - n_keep.log())
        if kind == "none":
            b = 0.0
        elif kind == "moving":
            b = self._moving(returns)
        elif kind == "optimal_per_coordinate":
            b = pgpe_optimal_baseline_per_coordinate(theta, returns, eta, tau, log_w, self.leave_one_out)
        elif self.symmetric:
            b = pgpe_optimal_baseline_blockwise(theta, returns, eta, tau, log_w, self.leave_one_out)
        else:
            b = pgpe_optimal_baseline(theta, returns, eta, tau, log_w, self.leave_one_out)
        c_eta, c_tau, s_eta, s_tau = scaled_advantage_coefficients(returns, b, log_w if log_w_est is None else log_w_est)
        return theta, c_eta, c_tau, s_eta, s_tau, b, log_w, truncated

    def _detached(self, eta: torch.Tensor, tau: torch.Tensor):
        """``(η, τ)`` detached, and their numpy views ``[∏B, d]`` for the compiled pass (None where
        it takes no numpy views: not CPU float32/float64, or not contiguous). Kept between calls:
        views of the parameters' memory, they see every in-place update (an optimiser step,
        ``load_state_dict``); made again when that memory or its layout changes (``.data =``,
        ``.to()``). Detaching and viewing cost ~10 µs a call, a third of the compiled pass at
        (10³, 12)."""
        views = self._rho_views
        if views is not None and _same_tensor(eta, views[0]) and _same_tensor(tau, views[1]):
            return views  # both alive: the same address is the same memory
        eta_d, tau_d = eta.detach(), tau.detach()
        arrays = None
        if (_fused_numba.available(eta_d) and tau_d.dtype == eta_d.dtype and tau_d.is_cpu
                and eta_d.is_contiguous() and tau_d.is_contiguous()):
            d = eta_d.shape[-1]
            arrays = (eta_d.numpy().reshape(-1, d), tau_d.numpy().reshape(-1, d))
        self._rho_views = views = (eta_d, tau_d, arrays)
        return views

    def _fused_applies(self, n: int, d: int) -> bool:
        """Whether the options and n records of d dims per trial take the fused kernel."""
        return (
            self.weighting == "importance" and self.baseline_type == "optimal" and not self.symmetric
            and not self.leave_one_out and not self.self_normalize and n * d >= _FUSED_MIN_ELEMENTS
        )

    def estimate(self, theta, returns, log_q, eta, tau, iteration=None) -> PGPEEstimate:
        """The estimate at ρ = (eta, tau) (detached), once: the fused kernel where it applies
        (class docstring), the composition otherwise. Updates the moving-average state. With
        ``iteration`` (``[*B, n]`` or ``[n]``; ``reuse_window="max_ess"``) on each trial's
        max-ESS window, by the composition."""
        if self.shaping == "centered_rank":
            returns = centered_ranks(returns)
        if iteration is not None:
            return self._composed(theta, returns, log_q, eta, tau, iteration)
        if self._fused_applies(*theta.shape[-2:]) and fused_applicable(theta, returns, eta, tau, log_q):
            out = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, self.truncation, details=True)
            if out is not None and out.finite:
                return self._from_fused(out, tau, theta.shape[-2])
        return self._composed(theta, returns, log_q, eta, tau)

    def _from_fused(self, out, tau, n: int) -> PGPEEstimate:
        # scalar coefficients cₙ: both blocks' surrogate per coordinate is
        # 1/N Σₙ cₙ log N(θₙᵢ; ηᵢ, τᵢ) = −½ (τᵢ Ĝτᵢ + c̄) − c̄ (log τᵢ + ½ log 2π)
        g_eta, g_tau = out.grad_eta, out.grad_tau
        if self.natural:
            c_bar = out.mean_coef.unsqueeze(-1)
            per_coord = torch.addcmul(c_bar, tau, g_tau).mul_(-0.5).sub_(c_bar * (tau.log() + _LOG_SQRT_2PI))
            n_eta, n_tau = natural_gradient_scale(tau)
            g_eta, g_tau, c_eta, c_tau = g_eta * n_eta, g_tau * n_tau, c_bar * n_eta, c_bar * n_tau
            value = ((n_eta + n_tau) * per_coord).sum(-1)
            diagnostics = out.diagnostics
            if diagnostics is not None:  # those of the weights hold; ‖∇ρĴ‖ is the natural-scaled one's
                diagnostics = {**diagnostics, "grad_norm": torch.linalg.vector_norm(torch.cat((g_eta, g_tau), -1), dim=-1)}
        else:  # the same, summed over the d coordinates and both blocks: −Σ τ Ĝτ − 2 c̄ Σ (½ + log τ + ½ log 2π)
            value = out.value  # computed by the compiled whole-records pass
            if value is None:
                c_log = tau.log().sum(-1).add_(tau.shape[-1] * (0.5 + _LOG_SQRT_2PI))
                value = torch.addcmul((tau * g_tau).sum(-1), out.mean_coef, c_log, value=2.0).neg_()
            c_eta = c_tau = out.mean_coef  # [*B]: one c̄ for every coordinate (EstimatorSurrogate)
            diagnostics = out.diagnostics
        return PGPEEstimate(RhoGradient(g_eta, g_tau), c_eta, c_tau, value, out.baseline, out.log_weights, out.truncated, n, out.ess,
                            None, diagnostics)

    def _composed(self, theta, returns, log_q, eta, tau, iteration=None) -> PGPEEstimate:
        used, c_eta, c_tau, s_eta, s_tau, b, log_w, truncated = self._scaled_coefficients(
            theta, returns, log_q, eta, tau, iteration)
        if self.natural:
            n_eta, n_tau = natural_gradient_scale(tau)
            c_eta, c_tau = c_eta * n_eta.unsqueeze(-2), c_tau * n_tau.unsqueeze(-2)
        with torch.enable_grad():
            eta_, tau_ = eta.detach().requires_grad_(), tau.detach().requires_grad_()
            v_eta, v_tau = score_surrogate(used, eta_, tau_, c_eta, c_tau)
            d_eta, d_tau = torch.autograd.grad(-(v_eta.sum() + v_tau.sum()), (eta_, tau_))
        v_eta, v_tau = v_eta.detach(), v_tau.detach()
        m_eta = c_eta.mean(-2).expand_as(tau)
        m_tau = c_tau.mean(-2).expand_as(tau)
        if s_eta is None:  # coefficients as they are
            g = RhoGradient(-d_eta, -d_tau)
            value = v_eta.sum(-1) + v_tau.sum(-1)
        else:  # c = exp(s) ĉ: scale last (the value with one scale per trial: no ∞ − ∞)
            s_eta, s_tau = s_eta.squeeze(-2).expand_as(tau), s_tau.squeeze(-2).expand_as(tau)
            g = RhoGradient(unscale(-d_eta, s_eta), unscale(-d_tau, s_tau))
            m_eta, m_tau = unscale(m_eta, s_eta), unscale(m_tau, s_tau)
            top = torch.maximum(s_eta.amax(-1), s_tau.amax(-1))
            value = ((s_eta - top.unsqueeze(-1)).exp() * v_eta + (s_tau - top.unsqueeze(-1)).exp() * v_tau).sum(-1)
            return PGPEEstimate(g, m_eta, m_tau, value, b, log_w, truncated, used.shape[-2], None, top)
        return PGPEEstimate(g, m_eta, m_tau, value, b, log_w, truncated, used.shape[-2])

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        hp = self._modules["hyper_policy"]  # not LossModule.__getattr__'s chain: ~3 µs a call
        keys = self.tensor_keys
        eta, tau = hp.eta, hp.tau
        shape = eta.shape
        batch, d = shape[:-1], shape[-1]  # the trial dims *B and the parameters' d
        td = tensordict
        if self.weighting == "none":
            td = newest_iteration(td, keys.iteration, batch)
        dt, n = eta.dtype, check_record_batch(td, batch)
        per_record = (*batch, n)
        theta = read_entry(td, keys.theta, (*per_record, d), "theta", dt)
        returns = read_entry(td, keys.returns, per_record, "return", dt, scalar=True)
        log_q = None
        if self.weighting == "importance" and self.proposal == "mixture":
            log_q = self._mixture_log_prob(td, theta, batch)
        elif self.weighting == "importance":
            log_q = read_entry(td, keys.sample_log_prob, per_record, "sample_log_prob", dt, scalar=True)
        iteration = None
        if self.reuse_window == "max_ess":
            iteration = read_entry(td, keys.iteration, per_record, "iteration", None, scalar=True)
        eta_d, tau_d, rho_arrays = self._detached(eta, tau)
        est = None
        if iteration is None and self.shaping == "none" and self._fused_applies(n, d):
            # the records as read above fit fused_applicable: the compiled call without its checks
            out = compiled_whole(theta, returns, eta_d, tau_d, log_q, self.truncation, rho_arrays)
            if out is not None and out.finite:
                est = self._from_fused(out, tau_d, n)
        if est is None:
            with torch.no_grad():
                est = self.estimate(theta, returns, log_q, eta_d, tau_d, iteration)
        loss = EstimatorSurrogate.apply(eta, tau, None, None, est)  # at ρ itself
        diag = est.diagnostics
        if diag is not None:
            return self._output_of(loss, est.baseline, diag, diag["grad_norm"], est.n_used)  # b* [*B], computed there
        g = est.grad
        grad_norm = torch.linalg.vector_norm(torch.cat((g.eta, g.tau), -1), dim=-1)  # ‖∇ρĴ‖ over both blocks
        # max_ess: the dropped records carry log w = −inf; frac_truncated counts over the kept ones
        n_kept = None if iteration is None else est.log_weights.isfinite().sum(-1)
        return self._output(loss, est.baseline, est.log_weights, est.truncated, grad_norm, est.n_used, batch, eta, est.ess,
                            n_kept)


def _without_policy_contexts(cls: type) -> None:
    """TorchRL's ``LossModule`` metaclass runs every ``forward`` inside ``set_exploration_type``
    and ``set_recurrent_mode``, for the losses that sample a policy or unroll a recurrent one.
    :class:`PGPELoss` does neither (it reads records), and the two context managers cost ~14 µs a
    call, a tenth of the whole call at (10³, 12): its ``forward`` is taken without them (the
    ``dispatch`` wrapper, and so ``loss(theta=..., ...)``, stay)."""
    forward = cls.__dict__["forward"]
    if forward.__code__.co_name == "new_forward" and hasattr(forward, "__wrapped__"):  # torchrl's _forward_wrapper
        cls.forward = forward.__wrapped__


_without_policy_contexts(PGPELoss)
