"""What the Chapter 4 toy experiments share (§4.3.1; F4.1–F4.5): the six methods as estimator
calls on a batch of (reused) samples, the "true" gradient, and a batched learning loop.

The methods (§4.3.1, list after the setup):

==============  =======================  ========================================
PGPE            on-policy D^L only        Eq. 2.4
PGPE-OB         on-policy D^L only        Thm 3.4 baseline, plug-in
NIW-PGPE        all of D^{1:L}, w ≡ 1     §4.2.1 (inconsistent on purpose)
NIW-PGPE-OB     all of D^{1:L}, w ≡ 1     Thm 3.4 form of the baseline on them
IW-PGPE         all of D^{1:L}, w         §4.2.1, w(θ) = p(θ|ρ_L)/p(θ|ρ_l)
IW-PGPE-OB      all of D^{1:L}, w         Thm 4.2 baseline, plug-in
==============  =======================  ========================================

Each reused sample is weighted against the ρ_l that drew it (its own ``sample_log_prob``), as the
thesis' w(θ) = p(θ|ρ)/p(θ|ρ′) reads per sample; the plug-in baseline is estimated from the same
samples as the gradient, as in §4.3 ("using all collected data"), with the unbiased
leave-one-out variant of :func:`~pgpe_rl.estimators.pgpe_optimal_baseline` available.

Trials are leading tensor dims ``*B`` throughout (``docs/DESIGN.md``); every rollout of an
iteration is one batched call of :func:`~pgpe_rl.experiments.common.toy_returns`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from pgpe_rl.estimators import (
    RhoGradient,
    adaptive_step,
    hyper_log_prob,
    hyper_score,
    log_importance_weights,
    pgpe_gradient,
    pgpe_optimal_baseline,
)
from pgpe_rl._seeding import derive_seed, derived_generator
from pgpe_rl.experiments.common import toy_returns

__all__ = [
    "ToyMethod",
    "TOY_METHODS",
    "METHOD_STYLE",
    "ToyRuns",
    "stream_seed",
    "generator",
    "draw_theta",
    "method_gradient",
    "true_gradient",
    "learn",
    "signed_angle_deg",
]


@dataclass(frozen=True)
class ToyMethod:
    """A row of §4.3.1's method list: which samples, whether weighted, whether a baseline."""

    name: str
    reuse: Literal["none", "naive", "importance"]
    baseline: bool


TOY_METHODS: dict[str, ToyMethod] = {
    m.name: m
    for m in (
        ToyMethod("PGPE", "none", False),
        ToyMethod("PGPE-OB", "none", True),
        ToyMethod("NIW-PGPE", "naive", False),
        ToyMethod("NIW-PGPE-OB", "naive", True),
        ToyMethod("IW-PGPE", "importance", False),
        ToyMethod("IW-PGPE-OB", "importance", True),
    )
}

# colour and line style per method, dashed for the OB variants (all Chapter 4 toy figures)
METHOD_STYLE: dict[str, tuple[str, str]] = {
    "PGPE": ("tab:gray", "-"), "PGPE-OB": ("tab:gray", "--"),
    "NIW-PGPE": ("tab:blue", "-"), "NIW-PGPE-OB": ("tab:blue", "--"),
    "IW-PGPE": ("tab:red", "-"), "IW-PGPE-OB": ("tab:red", "--"),
}


def stream_seed(base: int, stream: str, index: int = 0) -> int:
    """A 63-bit seed from (base seed, stream name, index): independent streams per use
    (:func:`pgpe_rl._seeding.derive_seed`)."""
    return derive_seed(base, stream, index)


def generator(base: int, stream: str, index: int = 0) -> torch.Generator:
    return derived_generator(base, stream, index)


def draw_theta(eta: torch.Tensor, tau: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """θ ~ p(θ|ρ): ``[*B, d]`` → ``[*B, n, d]``."""
    eps = torch.randn((*eta.shape[:-1], n, eta.shape[-1]), generator=gen, dtype=eta.dtype)
    return eta.unsqueeze(-2) + tau.unsqueeze(-2) * eps


def method_gradient(
    method: ToyMethod,
    theta: torch.Tensor,
    returns: torch.Tensor,
    log_q: torch.Tensor,
    eta: torch.Tensor,
    tau: torch.Tensor,
    n_new: int,
    leave_one_out: bool = False,
) -> tuple[RhoGradient, torch.Tensor | None]:
    """The gradient estimate of ``method`` at ρ = (η, τ) from the samples so far.

    Args:
        theta, returns, log_q: every sample collected so far, oldest first (``[*B, n, d]``,
            ``[*B, n]``, ``[*B, n]``); ``log_q`` is log p(θ|ρ_l) under the ρ_l that drew it.
        eta, tau: the current ρ_L, ``[*B, d]``.
        n_new: how many of the samples (the last ones) were drawn from ρ_L: the on-policy
            methods use only those.
        leave_one_out: the unbiased leave-one-out optimal baseline instead of the thesis'
            plug-in (OB methods only).

    Returns:
        ``(gradient, log-weights or None)``.
    """
    if method.reuse == "none":
        theta, returns, log_q = theta[..., -n_new:, :], returns[..., -n_new:], log_q[..., -n_new:]
    log_w = log_importance_weights(theta, eta, tau, log_q) if method.reuse == "importance" else None
    b = pgpe_optimal_baseline(theta, returns, eta, tau, log_w, leave_one_out) if method.baseline else 0.0
    return pgpe_gradient(theta, returns, eta, tau, b, log_w), log_w


def true_gradient(
    eta: torch.Tensor, tau: torch.Tensor, n: int, horizon: int, gamma: float, seed: int
) -> tuple[RhoGradient, RhoGradient]:
    """The "true" gradient as the thesis approximates it (§4.3.1): plain PGPE (Eq. 2.4) from
    ``n`` on-policy samples per trial (n = 10 000 in the thesis).

    Returns:
        ``(gradient, its Monte Carlo variance)``: the variance of the mean, per coordinate
        (sample variance of Rₙ∇ log p(θₙ|ρ) over n), the noise this reference adds to a
        squared bias measured against it.
    """
    theta = draw_theta(eta, tau, n, generator(seed, "true_theta"))
    returns = toy_returns(theta, horizon, gamma, seed=stream_seed(seed, "true_env"))
    f_eta, f_tau = hyper_score(theta, eta, tau)
    t_eta, t_tau = returns[..., None] * f_eta, returns[..., None] * f_tau
    g = RhoGradient(t_eta.mean(-2), t_tau.mean(-2))
    return g, RhoGradient(t_eta.var(-2) / n, t_tau.var(-2) / n)


@dataclass
class ToyRuns:
    """Trajectories of a batched learning run (I iterations, trials ``*B``)."""

    eta: torch.Tensor  # [I+1, *B, d]: ρ_1 … ρ_{I+1}
    tau: torch.Tensor  # [I+1, *B, d]
    max_weight: torch.Tensor  # [I, *B]: max over the samples used of w at ρ_L (1 without weights)
    mean_return: torch.Tensor  # [I, *B]: mean return of the N samples drawn at iteration L


def learn(
    method: ToyMethod,
    eta0: torch.Tensor,
    tau0: torch.Tensor,
    *,
    n: int,
    iterations: int,
    horizon: int,
    gamma: float,
    seed: int,
    step: float = 0.1,
    tau_floor: float = 0.05,
    leave_one_out: bool = False,
    follow_true_gradient: int | None = None,
) -> ToyRuns:
    """Batched learning with ``method`` on the toy task: at each iteration draw N samples from
    ρ_L, add them to everything collected before, estimate the gradient, and take the thesis'
    step ρ ← ρ + (c/‖∇ρĴ‖) ∇ρĴ with the τ floor (§4.3.1: c = 0.1, floor 0.05).

    Args:
        eta0, tau0: ``[*B, d]`` initial ρ per trial.
        seed: base seed; iteration L draws θ and the env noise from their own streams.
        follow_true_gradient: if set, ρ moves along :func:`true_gradient` from this many
            on-policy samples instead of the method's estimate (the protocol of Fig. 4.1): the
            method is then only evaluated (its weights recorded), not followed.

    Returns:
        :class:`ToyRuns`.
    """
    eta, tau = eta0.clone(), tau0.clone()
    thetas, rets, logqs = [], [], []
    etas, taus, maxw, meanr = [eta], [tau], [], []
    for it in range(iterations):
        th = draw_theta(eta, tau, n, generator(seed, "theta", it))
        r = toy_returns(th, horizon, gamma, seed=stream_seed(seed, "env", it))
        thetas.append(th)
        rets.append(r)
        logqs.append(hyper_log_prob(th, eta, tau))
        theta, returns, log_q = torch.cat(thetas, -2), torch.cat(rets, -1), torch.cat(logqs, -1)
        g, log_w = method_gradient(method, theta, returns, log_q, eta, tau, n, leave_one_out)
        maxw.append(torch.ones_like(r[..., 0]) if log_w is None else log_w.amax(-1).exp())
        meanr.append(r.mean(-1))
        if follow_true_gradient is not None:
            g, _ = true_gradient(eta, tau, follow_true_gradient, horizon, gamma, stream_seed(seed, "true", it))
        eta, tau, _ = adaptive_step(eta, tau, g.eta, g.tau, step, tau_floor)
        etas.append(eta)
        taus.append(tau)
    return ToyRuns(torch.stack(etas), torch.stack(taus), torch.stack(maxw), torch.stack(meanr))


def signed_angle_deg(g: RhoGradient, ref: RhoGradient) -> torch.Tensor:
    """Signed angle from ``ref`` to ``g`` in the (η, τ) plane (d = 1), in degrees in (−180, 180]:
    positive when ``g`` is turned counter-clockwise from ``ref`` with η on the horizontal and τ
    on the vertical axis (the axes of Fig. 4.3/4.4). ``[*B]``."""
    ge, gt = g.eta[..., 0], g.tau[..., 0]
    re, rt = ref.eta[..., 0], ref.tau[..., 0]
    cross = re * gt - rt * ge
    dot = re * ge + rt * gt
    return torch.rad2deg(torch.atan2(cross, dot))
