"""Optimizers for the hyper-parameters, usable like any ``torch.optim`` optimizer.

:class:`NormalizedGradientAscent` is the thesis' rule ρ ← ρ + (c/‖∇ρĴ‖) ∇ρĴ (§4.3.1), written as a
descent on the loss modules' ``loss_*`` (whose gradient is −∇ρĴ). Plain ``torch.optim.SGD`` or
``Adam`` on the same loss work as well; after any of them call
:meth:`pgpe_rl.distributions.GaussianHyperPolicy.clamp_tau_` for the τ floor.
"""

from __future__ import annotations

import operator
from collections.abc import Iterable

import torch

from pgpe_rl.estimators.updates import averaged_fisher_step, fisher_normalized_step, normalized_step_size

__all__ = ["NormalizedGradientAscent", "ClipUp", "FisherNormalizedAscent"]


def _evaluate(closure):
    """The torch.optim closure contract: re-evaluate the loss with gradients on, if given."""
    if closure is None:
        return None
    with torch.enable_grad():
        return closure()


def _trial_norms(params: list[torch.Tensor], k: int) -> tuple[torch.Size, torch.Tensor]:
    """The trial dims and ‖g‖ per trial over all parameters of a group (raises if not finite)."""
    batch = params[0].shape[:k]
    sq = None
    for p in params:
        _check_trial_dims(p, k)
        if p.shape[:k] != batch:
            raise ValueError(f"all parameters of a group must share the trial dims {tuple(batch)}; got {tuple(p.shape)}")
        s = p.grad.square().reshape(*batch, -1).sum(-1)
        sq = s if sq is None else sq + s
    norm = sq.sqrt()
    if not bool(torch.isfinite(norm).all()):
        raise ValueError("gradient is not finite; refusing to step")
    return batch, norm


def _check_trial_dims(p: torch.Tensor, k) -> None:
    """``trial_dims`` k must be an int ≥ 0 that leaves p at least one dim of its own: with k ≥
    p.ndim every coordinate would be its own trial, and each would move by the whole step (a
    sign step, without an error)."""
    try:
        ok = not isinstance(k, bool) and operator.index(k) >= 0
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"trial_dims must be ≥ 0 (an int); got {k!r}")
    if p.ndim <= k:
        raise ValueError(
            f"trial_dims={k} leaves no dims of a parameter of shape {tuple(p.shape)} to normalise over "
            f"(each coordinate would be a trial of its own); use trial_dims < {p.ndim}"
        )


def _check_groups(optimizer: torch.optim.Optimizer) -> None:
    """:func:`_check_trial_dims` for every parameter of every group, at construction."""
    for group in optimizer.param_groups:
        for p in group["params"]:
            _check_trial_dims(p, group["trial_dims"])


def _per_trial(x: torch.Tensor, batch: torch.Size, p: torch.Tensor) -> torch.Tensor:
    return x.reshape(*batch, *([1] * (p.ndim - len(batch))))


class NormalizedGradientAscent(torch.optim.Optimizer):
    """p ← p − c · g/‖g‖, with ‖g‖ the norm over all parameters of a group, per trial.

    Args:
        params: parameters (e.g. ``[hyper_policy.eta, hyper_policy.tau]``), or param groups.
        lr: c, the length of every step in ρ-space (c = 0.1 toy/humanoid, c = 1 mountain car).
        trial_dims: how many leading dims of every parameter index independent trials; each
            trial gets its own norm (0: one norm over everything).

    Where a trial's ‖g‖ is zero its parameters are left unchanged bit for bit.
    """

    def __init__(self, params: Iterable[torch.Tensor] | Iterable[dict], lr: float = 0.1, trial_dims: int = 0):
        if not lr > 0:
            raise ValueError(f"lr (the step constant c) must be > 0; got {lr!r}")
        super().__init__(params, {"lr": lr, "trial_dims": trial_dims})
        _check_groups(self)

    @torch.no_grad()
    def step(self, closure=None):  # noqa: D102 - torch.optim contract
        loss = _evaluate(closure)
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            batch, norm = _trial_norms(params, group["trial_dims"])
            eps = normalized_step_size(norm, group["lr"])
            moving = norm > 0
            for p in params:
                new = p - _per_trial(eps, batch, p) * p.grad
                p.copy_(torch.where(_per_trial(moving, batch, p), new, p))
        return loss


class ClipUp(torch.optim.Optimizer):
    """ClipUp (Toklu et al. 2020), the default optimizer of evotorch's PGPE, per trial.

    v ← clip(m·v − lr·g/‖g‖, max_speed), p ← p + v, with g the gradient of the loss (−∇ρĴ),
    ‖g‖ over all parameters of a group and clip(x, s) = x·min(1, s/‖x‖). The normalised gradient
    makes the step length independent of the gradient's scale (as the thesis' ε = c/‖∇ρĴ‖ does);
    momentum accumulates consistent directions and the speed cap keeps it from overshooting.
    Where ‖g‖ = 0 the velocity only decays.

    Args:
        params: parameters or groups (typically ``[hyper_policy.eta]``, with τ in another group or
            optimizer).
        lr: the step size; max_speed: the speed cap (evotorch's default: 2·lr); momentum: m.
        trial_dims: leading dims indexing independent trials.
    """

    def __init__(self, params, lr: float = 0.15, momentum: float = 0.9, max_speed: float | None = None, trial_dims: int = 0):
        if not lr > 0:
            raise ValueError(f"lr must be > 0; got {lr!r}")
        if not 0 <= momentum < 1:
            raise ValueError(f"momentum must be in [0, 1); got {momentum!r}")
        max_speed = 2.0 * lr if max_speed is None else max_speed
        if not max_speed > 0:
            raise ValueError(f"max_speed must be > 0; got {max_speed!r}")
        super().__init__(params, {"lr": lr, "momentum": momentum, "max_speed": max_speed, "trial_dims": trial_dims})
        _check_groups(self)

    @torch.no_grad()
    def step(self, closure=None):  # noqa: D102 - torch.optim contract
        loss = _evaluate(closure)
        for group in self.param_groups:
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            batch, norm = _trial_norms(params, group["trial_dims"])
            eps = normalized_step_size(norm, group["lr"])
            velocities = []
            for p in params:
                state = self.state[p]
                if "velocity" not in state:
                    state["velocity"] = torch.zeros_like(p)
                velocities.append(group["momentum"] * state["velocity"] - _per_trial(eps, batch, p) * p.grad)
            speed = torch.sqrt(sum(v.square().reshape(*batch, -1).sum(-1) for v in velocities))
            safe = torch.where(speed > 0, speed, torch.ones_like(speed))
            ratio = torch.where(speed > group["max_speed"], group["max_speed"] / safe, torch.ones_like(speed))
            for p, v in zip(params, velocities):
                v = v * _per_trial(ratio, batch, p)
                self.state[p]["velocity"] = v
                p.add_(v)
        return loss


class FisherNormalizedAscent(torch.optim.Optimizer):
    """ρ ← ρ + c · F⁻¹g/√(gᵀF⁻¹g) per trial: the thesis' normalised step in the Fisher metric of
    p(θ|ρ) (:func:`pgpe_rl.estimators.fisher_normalized_step`; not in the thesis).

    Every step moves p(θ|ρ) by the same KL divergence ≈ c²/2, so the step in θ-units scales
    with τ. Give it the plain gradient (``PGPELoss(natural=False)``): it applies F⁻¹ itself.

    With ``average`` = β > 0 each step goes along an exponential average of the recent steps'
    unit directions, still of Fisher length c (:func:`pgpe_rl.estimators.averaged_fisher_step`);
    the average is the optimizer's state (``state[eta]["average_eta"]``, ``["average_tau"]``,
    ``[*B, d]``: checkpointed with its ``state_dict``).

    Args:
        eta: the hyper-policy's η parameter; tau: its τ parameter (read for the metric, and
            stepped too unless ``step_tau=False``, e.g. when τ has its own optimizer).
        lr: c. trial_dims: leading dims indexing independent trials (each its own norm); it can
            only be ``eta.ndim - 1`` (η is ``[*B, d]``), which is its default (``None``; before
            session 42 the default was 0, refused for a batched η).
        average: β of the direction average, 0 ≤ β < 1 (0: the step of the gradient alone).
        separate_tau: η and τ each take a step of Fisher length ``lr`` instead of sharing one
            (:func:`pgpe_rl.estimators.fisher_normalized_step`; not with ``average``).
    """

    def __init__(self, eta: torch.Tensor, tau: torch.Tensor, lr: float = 0.1, trial_dims: int | None = None,
                 step_tau: bool = True, average: float = 0.0, separate_tau: bool = False):
        if not lr > 0:
            raise ValueError(f"lr (the step length c in the Fisher metric) must be > 0; got {lr!r}")
        if eta.shape != tau.shape:
            raise ValueError(f"eta and tau must have the same shape; got {tuple(eta.shape)} and {tuple(tau.shape)}")
        if trial_dims is None:
            trial_dims = eta.ndim - 1
        if isinstance(trial_dims, bool) or trial_dims != eta.ndim - 1:
            raise ValueError(f"trial_dims must be eta.ndim - 1 = {eta.ndim - 1} (one norm per trial); got {trial_dims!r}")
        if not 0.0 <= average < 1.0:
            raise ValueError(f"average (β of the direction average) must be in [0, 1); got {average!r}")
        if separate_tau and (average > 0 or not step_tau):
            raise ValueError("separate_tau gives τ a step of its own: it needs step_tau=True and average=0")
        self._tau = tau
        self.step_tau = bool(step_tau)
        self.separate_tau = bool(separate_tau)
        super().__init__([eta, tau] if step_tau else [eta], {"lr": lr, "average": float(average)})

    @torch.no_grad()
    def step(self, closure=None):  # noqa: D102 - torch.optim contract
        loss = _evaluate(closure)
        for group in self.param_groups:
            eta = group["params"][0]
            if eta.grad is None:
                continue
            tau = self._tau
            g_tau = None
            if self.step_tau:
                g_tau = torch.zeros_like(tau) if tau.grad is None else -tau.grad
            beta = group.get("average", 0.0)
            if beta > 0:
                state = self.state[eta]
                previous = None
                if "average_eta" in state:
                    previous = (state["average_eta"], state.get("average_tau"))
                d_eta, d_tau, (m_eta, m_tau) = averaged_fisher_step(tau.detach(), -eta.grad, g_tau, group["lr"], beta, previous)
                state["average_eta"] = m_eta
                if m_tau is not None:
                    state["average_tau"] = m_tau
            else:
                d_eta, d_tau = fisher_normalized_step(tau.detach(), -eta.grad, g_tau, group["lr"], self.separate_tau)
            eta.add_(d_eta)
            if d_tau is not None:
                tau.add_(d_tau)
        return loss
