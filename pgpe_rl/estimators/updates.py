"""The thesis' update rule: ρ ← ρ + ε ∇ρĴ with ε = c/‖∇ρĴ‖ (Matsubara et al. 2010; §4.3.1),
and the floor on τ (§4.3.1: τ below 0.05 is set to 0.05; §3.4.1 footnote).

For use with torch.optim see :class:`pgpe_rl.optim.NormalizedGradientAscent` and
:meth:`pgpe_rl.distributions.GaussianHyperPolicy.clamp_tau_`.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "DEFAULT_TAU_FLOOR",
    "normalized_step_size",
    "clamp_tau",
    "bound_relative_change",
    "adaptive_step",
    "fisher_normalized_step",
    "averaged_fisher_step",
    "plateau_tau_growth",
    "stagnation_restart",
    "keep_best_search",
]

DEFAULT_TAU_FLOOR = 0.05


def normalized_step_size(grad_norm: torch.Tensor, c: float) -> torch.Tensor:
    """ε = c/‖∇ρĴ‖, and 0 where ‖∇ρĴ‖ = 0 (no step rather than 0/0 = NaN)."""
    if not c > 0:
        raise ValueError(f"step constant c must be > 0; got {c!r}")
    positive = grad_norm > 0
    return torch.where(positive, c / torch.where(positive, grad_norm, torch.ones_like(grad_norm)), torch.zeros_like(grad_norm))


def clamp_tau(tau: torch.Tensor, floor: float = DEFAULT_TAU_FLOOR) -> tuple[torch.Tensor, torch.Tensor]:
    """τ ← max(τ, floor) elementwise.

    Returns:
        ``(clamped τ, number of clamped coordinates per trial [*B])``.
    """
    if not floor > 0:
        raise ValueError(f"tau floor must be > 0; got {floor!r}")
    if bool(torch.isnan(tau).any()):  # NaN < floor is False: it would pass the floor unclamped and uncounted
        idx = tuple(int(i) for i in torch.isnan(tau).nonzero()[0])
        raise ValueError(f"tau is NaN at index {idx} (shape {tuple(tau.shape)}): the step that set it was not finite")
    below = tau < floor
    return torch.where(below, torch.full_like(tau, floor), tau), below.sum(-1)


def bound_relative_change(new: torch.Tensor, old: torch.Tensor, max_change: float) -> torch.Tensor:
    """Keep each coordinate of ``new`` within old·(1 ± max_change): a bound on the relative change
    of τ per update (evotorch's ``stdev_max_change``, 0.2 by default there; not in the thesis).
    It stops one noisy τ-gradient from collapsing the exploration."""
    if not max_change > 0:
        raise ValueError(f"max_change must be > 0; got {max_change!r}")
    return torch.minimum(torch.maximum(new, old * (1.0 - max_change)), old * (1.0 + max_change))


def adaptive_step(
    eta: torch.Tensor,
    tau: torch.Tensor,
    grad_eta: torch.Tensor,
    grad_tau: torch.Tensor,
    c: float,
    tau_floor: float = DEFAULT_TAU_FLOOR,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One ascent step ρ ← ρ + (c/‖∇ρĴ‖) ∇ρĴ per trial, then the τ floor.

    ‖∇ρĴ‖ is the norm over all 2d coordinates of ρ of each trial. Where it is zero (e.g. all
    returns equal with a baseline) ρ is returned unchanged bit for bit.

    Args:
        eta, tau, grad_eta, grad_tau: ``[*B, d]``.
        c: the step length (c = 0.1 toy and humanoid, c = 1 mountain car in the thesis).
        tau_floor: τ below it is set to it.

    Returns:
        ``(eta, tau, n_clamped [*B])``.
    """
    norm = torch.sqrt(grad_eta.square().sum(-1) + grad_tau.square().sum(-1))
    if not bool(torch.isfinite(norm).all()):
        raise ValueError("the gradient is not finite; refusing to update rho")
    eps = normalized_step_size(norm, c)[..., None]
    moving = (norm > 0)[..., None]
    eta = torch.where(moving, eta + eps * grad_eta, eta)
    tau = torch.where(moving, tau + eps * grad_tau, tau)
    tau, clamped = clamp_tau(tau, tau_floor)
    return eta, tau, clamped


def fisher_normalized_step(
    tau: torch.Tensor,
    grad_eta: torch.Tensor,
    grad_tau: torch.Tensor | None,
    c: float,
    separate_tau: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The thesis' step ε = c/‖∇ρĴ‖ measured in the Fisher metric of p(θ|ρ) (not in the thesis).

    Δρ = c · F⁻¹g / √(gᵀF⁻¹g), with F⁻¹ = diag(τ², τ²/2) the inverse Fisher information of the
    diagonal Gaussian for (η, τ) (:func:`pgpe_rl.estimators.natural_gradient_scale`): the natural
    gradient, scaled so that every step has length c in the Fisher metric, i.e.
    KL(p(θ|ρ) ‖ p(θ|ρ + Δρ)) = c²/2 + O(c³) (a trust region of fixed size; the thesis' rule
    fixes the Euclidean length of Δρ instead). Measured in units of τ, the step no longer depends
    on the scale of θ: it grows while τ is large (exploration, far from the optimum) and shrinks
    with τ (near it), where the thesis' unit step keeps jittering around good solutions. This is
    MushroomRL's ``AdaptiveOptimizer`` with the Fisher metric, per trial.

    Args:
        tau: ``[*B, d]``.
        grad_eta, grad_tau: the plain gradient ∇ρĴ, ``[*B, d]`` each; ``grad_tau=None`` steps η
            alone (τ stepped elsewhere): Δη = c · τ²g_η / ‖τ g_η‖.
        c: the step length in the Fisher metric.
        separate_tau: η and τ each take a step of Fisher length c of their own,
            Δη = c · τ²g_η/‖τ g_η‖ and Δτ = c · (τ²/2) g_τ/‖τ g_τ/√2‖ (each block's KL ≈ c²/2),
            instead of sharing one. Measured (``docs/gym.md``): on a linear policy over d
            coordinates the τ block's noise takes about half of a shared step (40–65 % on
            HalfCheetah-v5, d = 108), which slows η by √2 or more; there a shared step of
            length √2·c gained as much as the split (not adopted either way).

    Returns:
        ``(Δη, Δτ)`` (``Δτ`` is ``None`` when ``grad_tau`` is); zero where g = 0 (per block
        with ``separate_tau``).
    """
    if not c > 0:
        raise ValueError(f"step constant c must be > 0; got {c!r}")
    t2 = tau.square()
    sq = (t2 * grad_eta.square()).sum(-1)
    sq_tau = None if grad_tau is None else (0.5 * t2 * grad_tau.square()).sum(-1)
    total = sq if sq_tau is None else sq + sq_tau
    if not bool(torch.isfinite(total).all()):
        raise ValueError("the gradient is not finite; refusing to update rho")
    norm = sq.sqrt() if separate_tau else total.sqrt()
    eps = normalized_step_size(norm, c)[..., None]
    d_eta = eps * t2 * grad_eta
    if grad_tau is None:
        return d_eta, None
    eps_tau = normalized_step_size(sq_tau.sqrt(), c)[..., None] if separate_tau else eps
    return d_eta, eps_tau * 0.5 * t2 * grad_tau


def averaged_fisher_step(
    tau: torch.Tensor,
    grad_eta: torch.Tensor,
    grad_tau: torch.Tensor | None,
    c: float,
    beta: float,
    average: tuple[torch.Tensor, torch.Tensor | None] | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None, tuple[torch.Tensor, torch.Tensor | None]]:
    """:func:`fisher_normalized_step` along an exponential average of the recent steps'
    directions (not in the thesis).

    In the Fisher metric's own coordinates (ρ's displacement times F^½, F^½ = diag(1/τ, √2/τ)) the
    step of :func:`fisher_normalized_step` is c·u, with u = F^-½ g / ‖F^-½ g‖ the unit direction of
    the natural gradient (u_η = τ g_η / n, u_τ = τ g_τ / (√2 n), n = √(gᵀF⁻¹g)). This one keeps
    m ← β m + u across steps, per trial, and steps c along m:

        Δρ = c · F^-½ m / ‖m‖,   i.e.  Δη = c τ m_η / ‖m‖,   Δτ = c (τ/√2) m_τ / ‖m‖,

    so every step still moves p(θ|ρ) by KL ≈ c²/2, and only its direction changes. What the
    average is for: where N episodes estimate a gradient of d ≫ N coordinates (HalfCheetah-v5's
    linear policy: d = 108 from N = 32), each estimate's direction is mostly noise, independent from
    one batch to the next, and ρ's path is close to a random walk; the average keeps what the
    recent directions share and cancels part of the rest (the momentum of ClipUp and Adam, here
    in the trust region's metric; docs/gym.md has the measurement). β = 0 is
    :func:`fisher_normalized_step`'s step, up to rounding (the optimizer calls that one at β = 0,
    so a run without the average keeps its bits).

    Args:
        tau, grad_eta, grad_tau, c: as :func:`fisher_normalized_step` (``grad_tau=None`` steps η
            alone, and the average has no τ part).
        beta: the average's factor, 0 ≤ β < 1.
        average: the previous ``(m_η, m_τ)`` ``[*B, d]`` each (``m_τ`` None with ``grad_tau``),
            or None (zeros: the first step).

    Returns:
        ``(Δη, Δτ, (m_η, m_τ))``. Where g = 0 (a plateau) the trial takes no step and its average
        is kept as it was: the gradient methods' "no information, no step".
    """
    if not c > 0:
        raise ValueError(f"step constant c must be > 0; got {c!r}")
    if not 0.0 <= beta < 1.0:
        raise ValueError(f"beta (the direction average's factor) must be in [0, 1); got {beta!r}")
    u_eta = tau * grad_eta
    u_tau = None if grad_tau is None else tau * grad_tau / math.sqrt(2.0)
    sq = u_eta.square().sum(-1)
    if u_tau is not None:
        sq = sq + u_tau.square().sum(-1)
    norm = sq.sqrt()
    if not bool(torch.isfinite(norm).all()):
        raise ValueError("the gradient is not finite; refusing to update rho")
    moved = (norm > 0)[..., None]
    inv = normalized_step_size(norm, 1.0)[..., None]  # 1/n, 0 where n = 0
    m_eta0, m_tau0 = (torch.zeros_like(u_eta), None if u_tau is None else torch.zeros_like(u_tau)) if average is None else average
    if (m_eta0.shape != u_eta.shape) or ((m_tau0 is None) != (u_tau is None)) or (u_tau is not None and m_tau0.shape != u_tau.shape):
        raise ValueError(
            f"average must hold (m_eta, m_tau) shaped as the gradient {tuple(u_eta.shape)} (m_tau None exactly when "
            f"grad_tau is None); got {tuple(m_eta0.shape)} and {None if m_tau0 is None else tuple(m_tau0.shape)}"
        )
    m_eta = torch.where(moved, beta * m_eta0 + inv * u_eta, m_eta0)
    m_tau = None if u_tau is None else torch.where(moved, beta * m_tau0 + inv * u_tau, m_tau0)
    m_sq = m_eta.square().sum(-1)
    if m_tau is not None:
        m_sq = m_sq + m_tau.square().sum(-1)
    # m = 0 (a trial that never moved, or a new direction exactly opposite β m₀): no step there,
    # not 0/0
    scale = torch.where(moved, c * normalized_step_size(m_sq.sqrt(), 1.0)[..., None], torch.zeros_like(inv))
    d_eta = scale * tau * m_eta
    d_tau = None if m_tau is None else scale * tau / math.sqrt(2.0) * m_tau
    return d_eta, d_tau, (m_eta, m_tau)


def plateau_tau_growth(
    tau: torch.Tensor, returns: torch.Tensor, growth: float, tau_max: float, low: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Widen the search where the returns carry no information (not in the thesis).

    Where every return a trial's estimator uses is equal (a plateau: e.g. mountain car before
    any episode has reached the goal, where every return is the floor −17.43), every gradient
    estimate is exactly zero and PGPE would sample the same p(θ|ρ) forever; there τ ← min(g·τ,
    τ_max) (elementwise, never lowering a τ already above τ_max). Elsewhere τ is returned
    unchanged bit for bit.

    With ``low``, the lowest return the trial has sampled, a plateau counts only at that low:
    equal returns above it are a maximum the search climbed to (a return cap: every episode of
    InvertedPendulum-v5 balancing for the whole horizon), where widening would only throw the
    search off it.

    Args:
        tau: ``[*B, d]``. returns: ``[*B, n]``, the returns the estimator used.
        growth: g > 1. tau_max: the cap. low: ``[*B]`` or None (every plateau counts).

    Returns:
        ``(tau, plateau [*B])``.
    """
    if not growth > 1:
        raise ValueError(f"plateau growth must be > 1; got {growth!r}")
    if not tau_max > 0:
        raise ValueError(f"tau_max must be > 0; got {tau_max!r}")
    plateau = (returns == returns[..., :1]).all(-1)
    if low is not None:
        plateau = plateau & (returns[..., 0] <= low)
    grown = torch.maximum(torch.minimum(growth * tau, torch.full_like(tau, tau_max)), tau)
    return torch.where(plateau.unsqueeze(-1), grown, tau), plateau


def stagnation_restart(
    tau: torch.Tensor,
    best: torch.Tensor,
    stale: torch.Tensor,
    returns: torch.Tensor,
    patience: int,
    tau_restart: float | torch.Tensor,
    reset_best: bool = False,
    low: torch.Tensor | None = None,
    allow: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Widen the search again where it has stopped finding anything better (not in the thesis).

    A restart rule in the spirit of IPOP-CMA-ES (Auger & Hansen 2005), without its population
    growth: per trial, ``best`` is the highest return sampled so far and ``stale`` the number of
    iterations since it last rose. Where ``stale`` reaches ``patience``, τ ← max(τ, τ_restart)
    elementwise (η is kept here: the search restarts wide around where it converged; the caller
    may also re-draw η) and ``stale`` starts again from 0; elsewhere τ is returned unchanged bit
    for bit. With ``reset_best`` a restart also forgets the best (``best`` ← −∞ there): the new
    search is judged by what it finds itself, not against the search before it, which a fresh
    search from a new η would otherwise have to beat within ``patience`` iterations.

    With ``low``, the lowest return the trial's search has sampled, an iteration that samples its
    best again counts as a rise where the best is above that low: the search sits on a maximum it
    climbed to and cannot exceed (a return cap), not on a plateau it never left (where the best is
    the low: mountain car's floor, which still restarts). Returns that vary continuously never tie,
    so there nothing changes.

    With ``allow=False`` no trial restarts this iteration (the caller's "too late to start a
    search": fewer than ``patience`` iterations left); ``best`` and ``stale`` are updated as
    always, and τ is returned unchanged bit for bit.

    Args:
        tau: ``[*B, d]``. best, stale: ``[*B]`` (float, int64). returns: ``[*B, N]``, the returns
            of this iteration's fresh episodes. patience: ≥ 1. tau_restart: > 0, a scalar or
            one per coordinate (broadcast against τ).
            reset_best: forget the best where a trial restarts. low: ``[*B]`` or None (only a
            higher return is a rise). allow: whether a trial may restart this iteration.

    Returns:
        ``(tau, best, stale, restarted [*B])``.
    """
    if patience < 1:
        raise ValueError(f"restart patience must be ≥ 1; got {patience!r}")
    restart_tau = torch.as_tensor(tau_restart, dtype=tau.dtype, device=tau.device)
    if not bool((restart_tau > 0).all()):
        raise ValueError(f"the restart τ must be > 0; got {tau_restart!r}")
    new = returns.max(-1).values
    improved = new > best
    if low is not None:
        improved = improved | ((new == best) & (best > low))
    best = torch.maximum(best, new)
    stale = torch.where(improved, torch.zeros_like(stale), stale + 1)
    restarted = (stale >= patience) & allow
    widened = torch.maximum(tau, restart_tau.expand_as(tau))
    tau = torch.where(restarted.unsqueeze(-1), widened, tau)
    stale = torch.where(restarted, torch.zeros_like(stale), stale)
    if reset_best:
        best = torch.where(restarted, torch.full_like(best, -math.inf), best)
    return tau, best, stale, restarted


def keep_best_search(
    incumbent: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    candidate: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    ended: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The best search so far, per trial, for restarts that keep it (not in the thesis).

    Each of ``incumbent`` and ``candidate`` is ``(score [*B], eta [*B, d], tau [*B, d])``; the score
    of a search is the mean return of the fresh episodes of the iteration at which it ended (its
    estimate of J at the ρ it converged to, from episodes the run has paid for). Where ``ended``
    and the candidate's score is higher, the candidate replaces the incumbent; elsewhere the
    incumbent is returned unchanged bit for bit. The incumbent starts as ``(−∞, ·, ·)``.

    Returns:
        ``(score, eta, tau)`` of the new incumbent.
    """
    inc_score, inc_eta, inc_tau = incumbent
    score, eta, tau = candidate
    take = ended & (score > inc_score)
    return (
        torch.where(take, score, inc_score),
        torch.where(take.unsqueeze(-1), eta, inc_eta),
        torch.where(take.unsqueeze(-1), tau, inc_tau),
    )
