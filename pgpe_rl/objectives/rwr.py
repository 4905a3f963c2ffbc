"""Reward-weighted regression (RWR, §2.3.4) and R³ (§4.3.2) as a closed-form updater.

EM methods do not take gradient steps: each update *replaces* the policy's (M, σ) by the
maximiser of the EM lower bound. So this is not a loss module; its API is :meth:`step`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from pgpe_rl.distributions import LinearGaussianPolicyParams
from pgpe_rl.estimators import (
    DEFAULT_RIDGE,
    effective_sample_size,
    rwr_return_log_weights,
    rwr_update,
    statistics_rwr_update,
    trajectory_log_weights,
    truncate_log_weights,
)
from pgpe_rl.estimators.reinforce import statistics_log_weights
from pgpe_rl.estimators.rwr import RewardTransform
from pgpe_rl.objectives._common import (
    check_reuse_options,
    newest_iteration,
    read_family_records,
    read_per_record,
)

__all__ = ["RewardWeightedRegression"]


class RewardWeightedRegression(nn.Module):
    """The EM update of the Gaussian policy from reward-weighted regression.

    ====  =======================================================================================
    RWR   ``weighting="none"``: the newest iteration's records (Peters & Schaal 2007, §2.3.4)
    R³    ``weighting="importance"``: every stored record, its reward weight times its trajectory
          importance weight wᵛ = (Πₜ π(aₜ|sₜ; θ)/π(aₜ|sₜ; θ′))ᵛ (Hachiya et al. 2011)
    ====  =======================================================================================

    ``weighting="naive"`` reuses every record with w ≡ 1. The returns are mapped to non-negative
    weights by ``transform`` over the records used (see :mod:`pgpe_rl.estimators.rwr`).

    :meth:`step` (no gradient) computes (M̂, σ̂) (:func:`pgpe_rl.estimators.rwr_update`), writes
    them into ``policy.mu`` and ``policy.sigma`` in place, applies σ's floor
    (:meth:`~pgpe_rl.distributions.LinearGaussianPolicyParams.clamp_sigma_`), and returns the
    diagnostics that :class:`pgpe_rl.objectives.GaussianReinforceLoss` returns:

    * ``baseline``: the transform's reference return (min R for ``"shift"``, max R for ``"exp"``);
    * ``ess``: Kish's effective sample size of the total weights u·wᵛ;
    * ``max_log_weight`` / ``max_weight`` / ``frac_truncated``: of the importance weights
      (0 / 1 / 0 without them);
    * ``grad_norm``: the length ‖θ̂ − θ‖ of the update (there is no gradient);
    * ``n_records``; ``clamped``: σ entries set to the floor ``[*B]``.

    A trial whose returns are all equal is left unchanged bit for bit (no information in the
    reward weights; see :mod:`pgpe_rl.estimators.rwr`). Nothing is written if the update is not
    finite (a ``FloatingPointError`` is raised).

    Records of episodes that end early (``env=gym``; :func:`pgpe_rl.collectors.gaussian_episode_batch`)
    hold their ``length`` Lₙ and the trajectory statistics of the steps taken, and no ``features``
    or ``action``: the regression and the importance weights are then those of the steps taken,
    in float64 (:func:`pgpe_rl.estimators.statistics_rwr_update`). Fixed-length records are read
    step by step as before.

    Args:
        policy: holds M ``[*B, ℓ, k]`` and σ ``[*B, k]``.
        weighting: ``"none"``, ``"naive"`` or ``"importance"``.
        transform, beta: the reward transform (:func:`pgpe_rl.estimators.rwr_return_log_weights`).
        flatten: ν ∈ [0, 1] of the flattened importance weights wᵛ (1: plain weights).
        truncation: w ← min{w, c} before flattening (importance weighting only).
        ridge: λ of the relative ridge on the regression.
        sigma_per_step: σ² divided by T (the EM maximiser) or not (the printed §2.3.4 formula).
    """

    @dataclass
    class _AcceptedKeys:
        """Record keys read by the updater (see ``docs/DESIGN.md``)."""

        features: NestedKey = "features"
        action: NestedKey = "action"
        returns: NestedKey = "return"
        sample_log_prob: NestedKey = "sample_log_prob"
        iteration: NestedKey = "iteration"
        features_gram: NestedKey = "features_gram"
        features_action: NestedKey = "features_action"
        action_sq: NestedKey = "action_sq"
        length: NestedKey = "length"

    def __init__(
        self,
        policy: LinearGaussianPolicyParams,
        *,
        weighting: Literal["none", "naive", "importance"] = "none",
        transform: RewardTransform = "shift",
        beta: float = 10.0,
        flatten: float = 1.0,
        truncation: float | None = None,
        ridge: float = DEFAULT_RIDGE,
        sigma_per_step: bool = True,
    ) -> None:
        check_reuse_options(weighting, truncation)
        if transform not in ("shift", "exp", "none"):
            raise ValueError(f"transform must be 'shift', 'exp' or 'none'; got {transform!r}")
        if not beta > 0:
            raise ValueError(f"beta must be > 0; got {beta!r}")
        if not 0.0 <= flatten <= 1.0:
            raise ValueError(f"flatten (ν) must be in [0, 1]; got {flatten!r}")
        if not ridge >= 0:
            raise ValueError(f"ridge must be ≥ 0; got {ridge!r}")
        super().__init__()
        self.policy = policy
        self.weighting = weighting
        self.transform: RewardTransform = transform
        self.beta = float(beta)
        self.flatten = float(flatten)
        self.truncation = truncation
        self.ridge = float(ridge)
        self.sigma_per_step = bool(sigma_per_step)
        self.tensor_keys = self._AcceptedKeys()

    def set_keys(self, **kwargs: NestedKey) -> RewardWeightedRegression:
        """Rename the record keys read (as ``LossModule.set_keys``)."""
        names = {f.name for f in fields(self._AcceptedKeys)}
        for key, value in kwargs.items():
            if key not in names:
                raise ValueError(f"{key!r} is not a key of {type(self).__name__}; accepted: {sorted(names)}")
            setattr(self.tensor_keys, key, value)
        return self

    @torch.no_grad()
    def step(self, records: TensorDictBase) -> TensorDict:
        """One EM update from ``records`` (batch ``[*B, n]``, the store's window); see the class
        docstring for what it writes and returns."""
        pol, keys = self.policy, self.tensor_keys
        batch = pol.batch_shape
        td = newest_iteration(records, keys.iteration, batch) if self.weighting == "none" else records
        ell, k = pol.mu.shape[-2:]
        dt = pol.mu.dtype
        # episodes that ended early: the statistics of the steps taken and a length, no steps
        features, action, returns, stats, length = read_family_records(td, keys, batch, ell, k, dt)
        mu0, sigma0 = pol.mu.detach().clone(), pol.sigma.detach().clone()
        log_u, reference = rwr_return_log_weights(returns, self.transform, self.beta)
        zeros = torch.zeros(batch, dtype=dt, device=mu0.device)
        max_lw, frac = zeros, zeros
        log_total = log_u
        if self.weighting == "importance":
            log_q = read_per_record(td, keys.sample_log_prob, batch, (), "sample_log_prob", dt)
            if length is None:
                log_w = trajectory_log_weights(action, features, mu0, sigma0, log_q)
            else:
                f64 = torch.float64
                log_w = statistics_log_weights(stats, length, mu0.to(f64), sigma0.to(f64), log_q.to(f64)).to(dt)
            log_w, truncated = truncate_log_weights(log_w, self.truncation)
            max_lw, frac = log_w.amax(-1), truncated.to(dt).mean(-1)
            # ν = 0 must not turn an excluded record (log w = −inf) into weight 1: −inf · 0 = NaN
            log_total = log_u + torch.where(torch.isneginf(log_w), log_w, self.flatten * log_w)
        if length is None:
            mu, sigma = rwr_update(action, features, log_total, self.ridge, self.sigma_per_step)
        else:
            mu, sigma = statistics_rwr_update(stats, length, log_total.to(torch.float64), self.ridge, self.sigma_per_step)
            mu, sigma = mu.to(dt), sigma.to(dt)
        if not (bool(torch.isfinite(mu).all()) and bool(torch.isfinite(sigma).all())):
            raise FloatingPointError("the reward-weighted regression is not finite; the policy was not updated")
        # All returns equal: no information in the reward weights; the trial keeps (M, σ) bit
        # for bit (a choice: EM's bound is then flat or, under "exp", the plain refit).
        informative = returns.amax(-1) > returns.amin(-1)  # [*B]
        pol.mu.copy_(torch.where(informative[..., None, None], mu, mu0))
        pol.sigma.copy_(torch.where(informative[..., None], sigma, sigma0))
        clamped = pol.clamp_sigma_()
        step_len = torch.sqrt((pol.mu - mu0).square().sum((-1, -2)) + (pol.sigma - sigma0).square().sum(-1))
        dead = torch.isneginf(log_total).all(-1)
        ess = torch.where(dead, torch.full_like(zeros, float(returns.shape[-1])), effective_sample_size(log_total))
        return TensorDict(
            {
                "baseline": reference,
                "ess": ess,
                "max_log_weight": max_lw,
                "max_weight": max_lw.exp(),
                "frac_truncated": frac,
                "grad_norm": step_len,
                "n_records": torch.tensor(returns.shape[-1]),
                "clamped": clamped,
            },
            batch_size=[],
        )

    def extra_repr(self) -> str:
        trunc = "none" if self.truncation is None else f"{self.truncation:g}"
        return (
            f"weighting={self.weighting}, transform={self.transform}, beta={self.beta:g}, flatten={self.flatten:g}, "
            f"truncation={trunc}, ridge={self.ridge:g}, sigma_per_step={self.sigma_per_step}"
        )

