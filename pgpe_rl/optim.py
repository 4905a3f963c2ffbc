"""Optimizers for the hyper-parameters, usable like any ``torch.optim`` optimizer.

:class:`NormalizedGradientAscent` is the thesis' rule ρ ← ρ + (c/‖∇ρĴ‖) ∇ρĴ (§4.3.1), written as a
descent on the loss modules' ``loss_*`` (whose gradient is −∇ρĴ). Plain ``torch.optim.SGD`` or
``Adam`` on the same loss work as well; after any of them call
:meth:`pgpe_rl.distributions.GaussianHyperPolicy.clamp_tau_` for the τ floor.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

from pgpe_rl.estimators.updates import normalized_step_size

__all__ = ["NormalizedGradientAscent"]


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
        if trial_dims < 0:
            raise ValueError(f"trial_dims must be ≥ 0; got {trial_dims!r}")
        super().__init__(params, {"lr": lr, "trial_dims": trial_dims})

    @torch.no_grad()
    def step(self, closure=None):  # noqa: D102 - torch.optim contract
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            k = group["trial_dims"]
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            batch = params[0].shape[:k]
            sq = None
            for p in params:
                if p.shape[:k] != batch:
                    raise ValueError(
                        f"all parameters of a group must share the trial dims {tuple(batch)}; got {tuple(p.shape)}"
                    )
                s = p.grad.square().reshape(*batch, -1).sum(-1)
                sq = s if sq is None else sq + s
            norm = sq.sqrt()
            if not bool(torch.isfinite(norm).all()):
                raise ValueError("gradient is not finite; refusing to step")
            eps = normalized_step_size(norm, group["lr"])
            moving = norm > 0
            for p in params:
                shape = (*batch, *([1] * (p.ndim - k)))
                new = p - eps.reshape(shape) * p.grad
                p.copy_(torch.where(moving.reshape(shape), new, p))
        return loss
