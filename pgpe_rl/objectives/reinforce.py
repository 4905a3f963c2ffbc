"""The REINFORCE family (Eq. 2.2, §3.3.1, §4.3.2) as a TorchRL ``LossModule``.

TorchRL's own ``ReinforceLoss`` needs a critic; these methods have none (the baseline is a
constant), hence this module.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from pgpe_rl.distributions import LinearGaussianPolicyParams
from pgpe_rl.estimators import (
    optimal_constant_baseline,
    policy_log_prob,
    reinforce_optimal_baseline,
    trajectory_log_weights,
    trajectory_scores,
)
from pgpe_rl.estimators._checks import check_returns
from pgpe_rl.estimators.baselines import unscale
from pgpe_rl.estimators.reinforce import _validate as validate_trajectories
from pgpe_rl.estimators.reinforce import reinforce_coefficients, scaled_estimate, statistics_terms
from pgpe_rl.objectives._common import SampleReuseLoss, newest_iteration, read_family_records, read_per_record

__all__ = ["GaussianReinforceLoss"]


class GaussianReinforceLoss(SampleReuseLoss):
    """Loss whose gradient with respect to the Gaussian policy's (M, σ) is minus a REINFORCE
    estimate.

    ==================  =================================================================
    REINFORCE           ``baseline="none"`` (Eq. 2.2)
    REINFORCE-MB / -OB  ``baseline="moving" | "optimal"`` (§3.3.1, Peters & Schaal 2006)
    IW-REINFORCE-OB     ``weighting="importance", baseline="optimal"`` (§4.3.2): trajectory
                        weights Πₜ π(aₜ|sₜ; θ)/π(aₜ|sₜ; θ′)
    ==================  =================================================================

    Input: records with batch ``[*B, n]`` holding ``features`` ``[T, ℓ]``, ``action`` ``[T, k]``,
    the return, and for importance weighting Σₜ log π(aₜ|sₜ; θ′) (``sample_log_prob``).
    Records that also hold the trajectory statistics (``features_gram`` Σₜ φₜφₜᵀ ``[ℓ, ℓ]``,
    ``features_action`` Σₜ φₜaₜᵀ ``[ℓ, k]``, ``action_sq`` Σₜ aₜ⊙aₜ ``[k]``, float64, written by
    :func:`pgpe_rl.collectors.gaussian_batch`; :func:`~pgpe_rl.estimators.reinforce.
    trajectory_statistics`) are read through them: every term (log-weights, b*, the scores and
    the surrogate's Σₜ log π) in one pass of O(ℓ²k) per record instead of four of O(T·ℓ·k), in
    float64 whatever the policy's dtype (the error of this form: the module docstring of
    :mod:`pgpe_rl.estimators.reinforce`). The statistics are trusted to be those of the records'
    ``features`` and ``action``; records without them take the trajectory form. Records of
    episodes that end early (``env=gym``; :func:`pgpe_rl.collectors.gaussian_episode_batch`) hold
    their ``length`` Lₙ and the statistics of the steps taken, and no ``features`` or ``action``
    (not read where ``length`` is present): every term is that of the steps taken
    (``statistics_terms`` with T per record).
    Output: ``loss_reinforce`` = −Σ_trials 1/n Σₙ cₙ Σₜ log π(aₜ|sₜ; M, σ) with the coefficients
    cₙ = wₙ (Rₙ − b) computed without gradient, so −∇ loss is exactly the estimator
    (:func:`~pgpe_rl.estimators.reinforce_estimate`: where a weight leaves the float range, ±inf
    with the estimate's sign, never NaN); and the diagnostics of :class:`pgpe_rl.objectives.PGPELoss`.

    Args:
        policy: holds M ``[*B, ℓ, k]`` and σ ``[*B, k]``.
        baseline: ``"none"``, ``"moving"`` (on-policy only) or ``"optimal"``.
        weighting: ``"none"`` (newest iteration only), ``"naive"`` or ``"importance"``.
        truncation, self_normalize, xi, leave_one_out: as for :class:`PGPELoss`.
    """

    @dataclass
    class _AcceptedKeys:
        """Record keys read by the loss (see ``docs/DESIGN.md``)."""

        features: NestedKey = "features"
        action: NestedKey = "action"
        returns: NestedKey = "return"
        sample_log_prob: NestedKey = "sample_log_prob"
        iteration: NestedKey = "iteration"
        features_gram: NestedKey = "features_gram"
        features_action: NestedKey = "features_action"
        action_sq: NestedKey = "action_sq"
        length: NestedKey = "length"

    default_keys = _AcceptedKeys
    out_keys = ["loss_reinforce", "baseline", "ess", "max_log_weight", "max_weight", "frac_truncated", "grad_norm", "n_records"]
    _LOSS_KEY = "loss_reinforce"

    def __init__(
        self,
        policy: LinearGaussianPolicyParams,
        *,
        baseline: Literal["none", "moving", "optimal"] = "optimal",
        weighting: Literal["none", "naive", "importance"] = "none",
        truncation: float | None = None,
        self_normalize: bool = False,
        xi: float = 0.1,
        leave_one_out: bool = False,
    ) -> None:
        super().__init__(
            policy.batch_shape, policy.mu, baseline=baseline, weighting=weighting, truncation=truncation,
            self_normalize=self_normalize, xi=xi, leave_one_out=leave_one_out,
        )
        self.policy = policy

    def _record_keys(self) -> list:
        k = self.tensor_keys
        keys = [k.features, k.action, k.returns]
        if self.weighting == "importance":
            keys.append(k.sample_log_prob)
        if self.weighting == "none":  # the newest iteration's records only, where the entry is present
            keys.append(k.iteration)
        return keys

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        pol, keys = self.policy, self.tensor_keys
        batch = pol.batch_shape
        td = tensordict
        if self.weighting == "none":
            td = newest_iteration(td, keys.iteration, batch)
        ell, k = pol.mu.shape[-2:]
        dt = pol.mu.dtype
        # episodes that ended early: T per record, statistics only
        features, action, returns, stats, length = read_family_records(td, keys, batch, ell, k, dt, statistics=True)
        mu, sigma = pol.mu, pol.sigma
        log_q = None
        if self.weighting == "importance":
            log_q = read_per_record(td, keys.sample_log_prob, batch, (), "sample_log_prob", dt)
        if stats is None:  # the trajectory form: four passes over the T steps
            with torch.no_grad():
                mu_d, sigma_d = mu.detach(), sigma.detach()
                validate_trajectories(action, features, mu_d, sigma_d, returns)  # before the moving state moves
                raw_log_w = None if log_q is None else trajectory_log_weights(action, features, mu_d, sigma_d, log_q)
                s_mu, s_sigma = trajectory_scores(action, features, mu_d, sigma_d)
            logp = policy_log_prob(action, features, mu, sigma).sum(-1)  # [*B, n]
        else:  # the statistics form: one pass of O(ℓ²k), differentiable in (M, σ) through log_prob
            check_returns(returns, batch, returns.shape[-1])
            f64 = torch.float64
            steps = features.shape[-2] if length is None else length
            terms = statistics_terms(stats, steps, mu.to(f64), sigma.to(f64), None if log_q is None else log_q.to(f64))
            logp = terms.log_prob.to(dt)
            s_mu, s_sigma = terms.score_mu.detach().to(dt), terms.score_sigma.detach().to(dt)
            raw_log_w = None if log_q is None else terms.log_weights.detach().to(dt)
        with torch.no_grad():
            log_w = truncated = None
            if raw_log_w is not None:
                log_w, truncated = self._post_process(raw_log_w)
            if self.baseline_type == "none":
                b = 0.0
            elif self.baseline_type == "moving":
                b = self._moving(returns)
            elif stats is None:
                b = reinforce_optimal_baseline(action, features, mu.detach(), sigma.detach(), returns, log_w, self.leave_one_out)
            else:
                q = s_mu.square().sum((-1, -2)) + s_sigma.square().sum(-1)
                b = optimal_constant_baseline(returns, q, log_w, self.leave_one_out)
            c, scale = reinforce_coefficients(returns, b, log_w)  # plain unless one overflows
            grad = scaled_estimate(c, scale, s_mu, s_sigma)
            c = c[..., 0]  # [*B, n]
        if scale is None:
            surrogate = (c * logp).mean(-1)
            loss = -surrogate.sum()
        else:  # a weight beyond the float range: S = exp(m) Σ ĉ log π per trial, its gradient the estimate's ±inf
            scale = scale[..., 0, 0]  # [*B]
            top = scale.amax() if scale.ndim else scale  # trials on one scale: ±inf, never +inf − inf
            value = -unscale(((c * logp.detach()).mean(-1) * (scale - top).exp()).sum(), top)
            loss = _GivenGradient.apply(mu, sigma, value, grad.mu.neg(), grad.sigma.neg())
        return self._output(loss, b, log_w, truncated, grad.norm(), returns.shape[-1], batch, mu)


class _GivenGradient(torch.autograd.Function):
    """``value`` whose gradient with respect to (M, σ) is the given one (the loss of a REINFORCE
    estimate whose weights overflow: autograd through Σ cₙ log π would form +inf − inf)."""

    @staticmethod
    def forward(ctx, mu, sigma, value, grad_mu, grad_sigma):
        ctx.save_for_backward(grad_mu, grad_sigma)
        return value.clone()

    @staticmethod
    def backward(ctx, grad_output):
        grad_mu, grad_sigma = ctx.saved_tensors
        return grad_output * grad_mu, grad_output * grad_sigma, None, None, None
