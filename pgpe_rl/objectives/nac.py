"""The episodic natural actor-critic (eNAC, §2.3.2) and TIW-eNAC (§4.3.2) as a TorchRL
``LossModule`` whose gradient is minus the natural gradient."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey

from pgpe_rl.distributions import LinearGaussianPolicyParams
from pgpe_rl.estimators import (
    DEFAULT_RIDGE,
    PolicyGradient,
    effective_sample_size,
    enac_regression,
    flat_trajectory_scores,
    statistics_enac_gradient,
    trajectory_log_weights,
    truncate_log_weights,
)
from pgpe_rl.estimators.reinforce import _validate
from pgpe_rl.objectives._common import (
    RecordKeysLoss,
    check_reuse_options,
    newest_iteration,
    read_family_records,
    read_per_record,
)

__all__ = ["EpisodicNACLoss"]


class EpisodicNACLoss(RecordKeysLoss):
    """Loss whose gradient with respect to the Gaussian policy's (M, σ) is minus the eNAC
    natural-gradient estimate g (:func:`pgpe_rl.estimators.enac_gradient`).

    ========  ================================================================================
    eNAC      ``weighting="none"`` (on-policy, the newest iteration; Peters & Schaal 2008)
    TIW-eNAC  ``weighting="importance", truncation=2.0`` (§4.3.2): every stored record, weighted
              by its trajectory weight min{Πₜ π(aₜ|sₜ; θ)/π(aₜ|sₜ; θ′), 2} (Wawrzynski 2009)
    ========  ================================================================================

    ``loss_enac`` = −Σ_trials ⟨g, θ⟩ with g computed without gradient, so −∇θ loss = g exactly;
    with :class:`pgpe_rl.optim.NormalizedGradientAscent` the step is θ ← θ + ε g/‖g‖ (the thesis'
    rule, ε = c/‖g‖). The regression's constant (eNAC's baseline, an estimate of J(θ)) is
    reported as ``baseline``; the other outputs are the diagnostics of
    :class:`pgpe_rl.objectives.GaussianReinforceLoss`.

    Records of episodes that end early (``env=gym``; :func:`pgpe_rl.collectors.gaussian_episode_batch`)
    hold their ``length`` Lₙ and the trajectory statistics of the steps taken, and no ``features``
    or ``action``: ψₙ and the log-weights are then those of the steps taken, in float64
    (:func:`pgpe_rl.estimators.statistics_enac_gradient`). Fixed-length records are read step by step
    as before, statistics or not (the thesis' results, bit for bit).

    Args:
        policy: holds M ``[*B, ℓ, k]`` and σ ``[*B, k]``.
        weighting: ``"none"`` (newest iteration only), ``"naive"`` (all records, w ≡ 1) or
            ``"importance"``.
        truncation: w ← min{w, c} (importance weighting only); ``None`` for none.
        ridge: λ of the relative ridge on the regression (see :mod:`pgpe_rl.estimators.nac`).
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
    out_keys = ["loss_enac", "baseline", "ess", "max_log_weight", "max_weight", "frac_truncated", "grad_norm", "n_records"]

    def __init__(
        self,
        policy: LinearGaussianPolicyParams,
        *,
        weighting: Literal["none", "naive", "importance"] = "none",
        truncation: float | None = None,
        ridge: float = DEFAULT_RIDGE,
    ) -> None:
        check_reuse_options(weighting, truncation)
        if not ridge >= 0:
            raise ValueError(f"ridge must be ≥ 0; got {ridge!r}")
        super().__init__()
        self.policy = policy
        self.weighting = weighting
        self.truncation = truncation
        self.ridge = float(ridge)
        self._in_keys = None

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
        td = newest_iteration(tensordict, keys.iteration, batch) if self.weighting == "none" else tensordict
        ell, k = pol.mu.shape[-2:]
        dt = pol.mu.dtype
        # episodes that ended early: the statistics of the steps taken and a length, no steps
        features, action, returns, stats, length = read_family_records(td, keys, batch, ell, k, dt)
        with torch.no_grad():
            mu_d, sigma_d = pol.mu.detach(), pol.sigma.detach()
            log_w = None
            zeros = torch.zeros(batch, dtype=dt, device=mu_d.device)
            ess = torch.full(batch, float(returns.shape[-1]), dtype=dt, device=mu_d.device)
            max_lw, frac = zeros, zeros
            log_q = None
            if self.weighting == "importance":
                log_q = read_per_record(td, keys.sample_log_prob, batch, (), "sample_log_prob", dt)
            if length is not None:
                f64 = torch.float64
                g, baseline, log_w, truncated = statistics_enac_gradient(
                    stats, length, mu_d.to(f64), sigma_d.to(f64), returns.to(f64),
                    None if log_q is None else log_q.to(f64), self.truncation, self.ridge,
                )
                g = PolicyGradient(g.mu.to(dt), g.sigma.to(dt))
                baseline = baseline.to(dt)
                if log_w is not None:
                    log_w = log_w.to(dt)
            else:
                if log_q is not None:
                    log_w, truncated = truncate_log_weights(
                        trajectory_log_weights(action, features, mu_d, sigma_d, log_q), self.truncation
                    )
                else:
                    _validate(action, features, mu_d, sigma_d, returns)  # trajectory_log_weights does it above
                # = enac_gradient, without a second validation pass over the records
                scores = flat_trajectory_scores(action, features, mu_d, sigma_d)
                flat, baseline = enac_regression(scores, returns, log_w, self.ridge)
                g = PolicyGradient(flat[..., : ell * k].unflatten(-1, (ell, k)), flat[..., ell * k :])
            if log_w is not None:
                ess, max_lw, frac = effective_sample_size(log_w), log_w.amax(-1), truncated.to(dt).mean(-1)
        surrogate = (g.mu * pol.mu).sum((-1, -2)) + (g.sigma * pol.sigma).sum(-1)  # [*B]
        return TensorDict(
            {
                "loss_enac": -surrogate.sum(),
                "baseline": baseline,
                "ess": ess,
                "max_log_weight": max_lw,
                "max_weight": max_lw.exp(),
                "frac_truncated": frac,
                "grad_norm": g.norm(),
                "n_records": torch.tensor(returns.shape[-1]),
            },
            batch_size=[],
        )
