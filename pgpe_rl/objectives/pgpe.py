"""The PGPE family as a TorchRL ``LossModule``: a thin shell over :mod:`pgpe_rl.estimators`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from pgpe_rl.distributions import GaussianHyperPolicy
from pgpe_rl.estimators import (
    advantage_coefficients,
    centered_ranks,
    hyper_log_prob_terms,
    hyper_score,
    log_importance_weights,
    natural_gradient_scale,
    pgpe_optimal_baseline,
    pgpe_optimal_baseline_blockwise,
    pgpe_optimal_baseline_per_coordinate,
    score_gradient,
    symmetric_coefficients,
    symmetric_optimal_baseline,
    symmetric_split,
)
from pgpe_rl.objectives._common import SampleReuseLoss, newest_iteration, read_per_record

__all__ = ["PGPELoss"]

Baseline = Literal["none", "moving", "optimal", "optimal_per_coordinate"]
Weighting = Literal["none", "naive", "importance"]
Shaping = Literal["none", "centered_rank"]


class PGPELoss(SampleReuseLoss):
    """Loss whose gradient with respect to ρ = (η, τ) is minus a PGPE gradient estimate.

    The method rows of ``EXPERIMENTS.md`` are option combinations:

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

    Output: ``loss_pgpe`` = −Σ_trials surrogate, where the surrogate
    1/n Σₙ Σᵢ (c^η_{n,i} log p(θₙᵢ|ηᵢ, sg τᵢ) + c^τ_{n,i} log p(θₙᵢ|sg ηᵢ, τᵢ)) has the
    coefficients c = w (R − b) computed by the estimators without gradient, so that
    −∇ρ loss_pgpe is exactly the estimator (b and w are constants of the estimator, Thm 3.4 /
    4.2). Also the diagnostics ``baseline``, ``ess``, ``max_log_weight``, ``max_weight``,
    ``frac_truncated``, ``grad_norm`` (each ``[*B]``) and ``n_records``.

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
    ) -> None:
        if shaping not in ("none", "centered_rank"):
            raise ValueError(f"shaping must be 'none' or 'centered_rank'; got {shaping!r}")
        super().__init__(
            hyper_policy.batch_shape, hyper_policy.eta, baseline=baseline, weighting=weighting, truncation=truncation,
            self_normalize=self_normalize, xi=xi, leave_one_out=leave_one_out,
        )
        self.hyper_policy = hyper_policy
        self.symmetric = bool(symmetric)
        self.shaping = shaping
        self.natural = bool(natural)

    def _record_keys(self) -> list:
        keys = [self.tensor_keys.theta, self.tensor_keys.returns]
        if self.weighting == "importance":
            keys.append(self.tensor_keys.sample_log_prob)
        return keys

    # -- the estimator, without gradient -------------------------------------------------
    def coefficients(self, theta, returns, log_q, eta, tau):
        """(samples used, c_eta, c_tau, baseline, log_weights, truncated mask) — no gradient."""
        if self.shaping == "centered_rank":
            returns = centered_ranks(returns)
        used, c_eta, c_tau, b, log_w, truncated = self._coefficients(theta, returns, log_q, eta, tau)
        if self.natural:
            s_eta, s_tau = natural_gradient_scale(tau)
            c_eta, c_tau = c_eta * s_eta.unsqueeze(-2), c_tau * s_tau.unsqueeze(-2)
        return used, c_eta, c_tau, b, log_w, truncated

    def _coefficients(self, theta, returns, log_q, eta, tau):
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
            return plus, c_eta, c_tau, b, None, None
        log_w = truncated = None
        if self.weighting == "importance":
            log_w, truncated = self._post_process(log_importance_weights(theta, eta, tau, log_q))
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
        c_eta, c_tau = advantage_coefficients(returns, b, log_w)
        return theta, c_eta, c_tau, b, log_w, truncated

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        hp = self.hyper_policy
        keys = self.tensor_keys
        td = tensordict
        if self.weighting == "none":
            td = newest_iteration(td, keys.iteration, hp.batch_shape)
        dt = hp.eta.dtype
        theta = read_per_record(td, keys.theta, hp.batch_shape, (hp.dim,), "theta", dt)
        returns = read_per_record(td, keys.returns, hp.batch_shape, (), "return", dt)
        log_q = None
        if self.weighting == "importance":
            log_q = read_per_record(td, keys.sample_log_prob, hp.batch_shape, (), "sample_log_prob", dt)
        eta, tau = hp.eta, hp.tau
        with torch.no_grad():
            eta_d, tau_d = eta.detach(), tau.detach()
            used, c_eta, c_tau, b, log_w, truncated = self.coefficients(theta, returns, log_q, eta_d, tau_d)
            f_eta, f_tau = hyper_score(used, eta_d, tau_d)
            grad = score_gradient(f_eta, f_tau, c_eta, c_tau)
        lp_eta = hyper_log_prob_terms(used, eta, tau_d)
        lp_tau = hyper_log_prob_terms(used, eta_d, tau)
        surrogate = ((c_eta * lp_eta).sum(-1) + (c_tau * lp_tau).sum(-1)).mean(-1)
        return self._output(-surrogate.sum(), b, log_w, truncated, grad.norm(), used.shape[-2], hp.batch_shape, eta)
