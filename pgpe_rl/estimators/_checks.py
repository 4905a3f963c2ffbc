"""Input validation shared by the estimators.

Every check raises before any computation, with a message that names the argument, the
expected shape and the value received (``../shared/RELIABILITY.md``).
"""

from __future__ import annotations

import torch

__all__ = [
    "check_finite",
    "check_hyper_params",
    "check_samples",
    "check_returns",
    "check_per_sample",
    "check_log_weights",
    "check_inputs",
]


def _first_bad_index(x: torch.Tensor) -> tuple[int, ...]:
    bad = (~torch.isfinite(x)).nonzero()
    return tuple(int(i) for i in bad[0])


def check_finite(name: str, x: torch.Tensor) -> None:
    """Raise ``ValueError`` naming ``name`` and the first index where ``x`` is NaN or ±inf."""
    if not bool(torch.isfinite(x).all()):
        idx = _first_bad_index(x)
        raise ValueError(
            f"{name} contains a non-finite value {x[idx].item()!r} at index {idx} "
            f"(shape {tuple(x.shape)})"
        )


def check_hyper_params(eta: torch.Tensor, tau: torch.Tensor, names: tuple[str, str] = ("eta", "tau")) -> None:
    """Check ρ = (η, τ): same shape ``[*B, d]``, finite, τ > 0; ``names`` are the arguments'
    names in the messages (e.g. a window's ``sampler_eta``/``sampler_tau``, ``[*B, N, d]``)."""
    e, t = names
    if eta.ndim < 1:
        raise ValueError(f"{e} must have shape [*B, d], got a scalar of shape {tuple(eta.shape)}")
    if eta.shape != tau.shape:
        raise ValueError(
            f"{e} and {t} must have the same shape [*B, d]; got {e} {tuple(eta.shape)} "
            f"and {t} {tuple(tau.shape)}"
        )
    check_finite(e, eta)
    check_finite(t, tau)
    if not bool((tau > 0).all()):
        idx = tuple(int(i) for i in (tau <= 0).nonzero()[0])
        raise ValueError(
            f"{t} must be > 0 everywhere (standard deviations); got {tau[idx].item()!r} at "
            f"index {idx} (shape {tuple(tau.shape)})"
        )


def check_samples(theta: torch.Tensor, eta: torch.Tensor, name: str = "theta") -> int:
    """Check θ has shape ``[*B, N, d]`` for η of shape ``[*B, d]``; return N."""
    if theta.ndim != eta.ndim + 1 or theta.shape[:-2] != eta.shape[:-1] or (
        theta.shape[-1] != eta.shape[-1]
    ):
        raise ValueError(
            f"{name} must have shape [*B, N, d] = [{', '.join(map(str, eta.shape[:-1]))}"
            f"{', ' if eta.ndim > 1 else ''}N, {eta.shape[-1]}] for eta of shape "
            f"{tuple(eta.shape)}; got {tuple(theta.shape)}"
        )
    if theta.shape[-2] == 0:
        raise ValueError(f"{name} holds no samples (N = 0); shape {tuple(theta.shape)}")
    check_finite(name, theta)
    return theta.shape[-2]


def check_per_sample(name: str, x: torch.Tensor, batch: torch.Size, n: int) -> None:
    """Check a per-sample scalar has shape ``[*B, N]``."""
    expected = (*batch, n)
    if tuple(x.shape) != expected:
        raise ValueError(f"{name} must have shape [*B, N] = {list(expected)}; got {tuple(x.shape)}")


def check_returns(returns: torch.Tensor, batch: torch.Size, n: int) -> None:
    """Check returns have shape ``[*B, N]`` and are finite (NaN returns are a bug upstream)."""
    check_per_sample("returns", returns, batch, n)
    check_finite("returns", returns)


def check_log_weights(log_weights: torch.Tensor, batch: torch.Size, n: int) -> None:
    """Log-weights ``[*B, N]``: −inf (weight 0) is allowed, NaN and +inf are not."""
    check_per_sample("log_weights", log_weights, batch, n)
    bad = torch.isnan(log_weights) | torch.isposinf(log_weights)
    if bool(bad.any()):
        idx = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(f"log_weights contains {log_weights[idx].item()!r} at index {idx} (shape {tuple(log_weights.shape)})")


def check_inputs(theta: torch.Tensor, returns: torch.Tensor, eta: torch.Tensor, tau: torch.Tensor) -> int:
    """The checks of an estimator's inputs in one call: ρ = (η, τ) (:func:`check_hyper_params`),
    θ ``[*B, N, d]`` (:func:`check_samples`) and the returns ``[*B, N]`` (:func:`check_returns`),
    all finite; returns N."""
    check_hyper_params(eta, tau)
    n = check_samples(theta, eta)
    check_returns(returns, eta.shape[:-1], n)
    return n
