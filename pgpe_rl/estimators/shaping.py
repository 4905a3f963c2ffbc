"""Fitness shaping and natural-gradient preconditioning: what modern ES practice adds to PGPE.

Neither is in the thesis; both are options of :class:`pgpe_rl.objectives.PGPELoss`, off by default.

* **Centered ranks** (Wierstra et al. 2014; evotorch's ``ranking_method="centered"``): returns are
  replaced by their ranks scaled to [−½, ½]. This makes the update invariant to monotone
  transformations of the return and robust to outliers, but it changes what the estimator
  estimates: the gradient of E[u(R)] for a rank utility u that depends on the whole batch, not
  ∇J. The optimal baseline of Thm 3.4/4.2 then minimises the variance of *that* estimator
  (the ranks have mean zero, so the baseline is small; with importance weights it is not zero).
  Equal returns share their mean rank, so a plateau of equal returns (mountain car before any
  episode reaches the goal) gives zero utilities and an exactly zero gradient. evotorch ranks
  equal fitnesses by their position instead, which there gives a gradient of pure noise that
  ClipUp follows at full speed: the same recipe with ties ranked by position fell from a median
  of 175 to more than 1000 episodes on mountain car (``docs/winning.md``).
* **Natural gradient** of the Gaussian hyper-policy: its Fisher information is diagonal,
  F = diag(1/τ², 2/τ²) for (η, τ), so F⁻¹∇ρJ multiplies the η block by τ² and the τ block by
  τ²/2. The thesis' ∇η ∝ 1/τ² takes huge steps along coordinates with small τ; the natural
  gradient is invariant to the scale of each coordinate of θ (evotorch's and Sehnke et al.'s
  updates have this form).
"""

from __future__ import annotations

import torch

from pgpe_rl.estimators._checks import check_finite

__all__ = ["centered_ranks", "natural_gradient_scale"]


def centered_ranks(returns: torch.Tensor) -> torch.Tensor:
    """Ranks of the returns along the last dim, scaled to [−½, ½]; ties share their mean rank.

    Args:
        returns: ``[*B, N]``.

    Returns:
        ``[*B, N]`` utilities with mean exactly 0 per trial (all 0 when every return is equal,
        and 0 for N = 1).

    Raises:
        ValueError: a NaN or ±inf return, named with its index (its rank would be finite, and
            the fault would reach the estimate unseen).
    """
    check_finite("returns", returns)
    n = returns.shape[-1]
    if n == 1:
        return torch.zeros_like(returns)
    # the mean rank of a group of ties is (#smaller) + (#equal − 1)/2
    if n <= 2048:  # pairwise comparisons: simple, and fast for the usual N
        less = (returns.unsqueeze(-1) > returns.unsqueeze(-2)).sum(-1)
        equal = (returns.unsqueeze(-1) == returns.unsqueeze(-2)).sum(-1)
        rank = less.to(returns.dtype) + 0.5 * (equal.to(returns.dtype) - 1.0)
    else:  # sort and binary search: O(N log N) memory-light
        sorted_r, order = returns.sort(-1)
        sorted_r = sorted_r.contiguous()
        first = torch.searchsorted(sorted_r, sorted_r, right=False).to(returns.dtype)
        last = torch.searchsorted(sorted_r, sorted_r, right=True).to(returns.dtype) - 1.0
        rank = torch.empty_like(returns).scatter_(-1, order, 0.5 * (first + last))
    return rank / (n - 1) - 0.5


def natural_gradient_scale(tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """F⁻¹ of the diagonal Gaussian hyper-policy, per coordinate: (τ², τ²/2) for (η, τ).

    Args:
        tau: ``[*B, d]``.

    Returns:
        ``(scale_eta, scale_tau)``, each ``[*B, d]``: the natural gradient is
        (scale_eta · ∇ηJ, scale_tau · ∇τJ).
    """
    t2 = tau.square()
    return t2, 0.5 * t2
