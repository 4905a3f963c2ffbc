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
    PolicyGradient,
    advantage_coefficients,
    policy_log_prob,
    reinforce_optimal_baseline,
    trajectory_log_weights,
    trajectory_scores,
)
from pgpe_rl.objectives._common import SampleReuseLoss, newest_iteration, read_gaussian_records, read_per_record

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
    Output: ``loss_reinforce`` = −Σ_trials 1/n Σₙ cₙ Σₜ log π(aₜ|sₜ; M, σ) with the coefficients
    cₙ = wₙ (Rₙ − b) computed without gradient, so −∇ loss is exactly the estimator; and the
    diagnostics of :class:`pgpe_rl.objectives.PGPELoss`.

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
        features, action, returns = read_gaussian_records(td, keys, batch, ell, k, dt)
        mu, sigma = pol.mu, pol.sigma
        with torch.no_grad():
            mu_d, sigma_d = mu.detach(), sigma.detach()
            log_w = truncated = None
            if self.weighting == "importance":
                log_q = read_per_record(td, keys.sample_log_prob, batch, (), "sample_log_prob", dt)
                log_w, truncated = self._post_process(trajectory_log_weights(action, features, mu_d, sigma_d, log_q))
            if self.baseline_type == "none":
                b = 0.0
            elif self.baseline_type == "moving":
                b = self._moving(returns)
            else:
                b = reinforce_optimal_baseline(action, features, mu_d, sigma_d, returns, log_w, self.leave_one_out)
            c, _ = advantage_coefficients(returns, b, log_w)
            c = c[..., 0]  # [*B, n]
            s_mu, s_sigma = trajectory_scores(action, features, mu_d, sigma_d)
            grad = PolicyGradient((c[..., None, None] * s_mu).mean(-3), (c[..., None] * s_sigma).mean(-2))
        logp = policy_log_prob(action, features, mu, sigma).sum(-1)  # [*B, n]
        surrogate = (c * logp).mean(-1)
        return self._output(-surrogate.sum(), b, log_w, truncated, grad.norm(), returns.shape[-1], batch, mu)
