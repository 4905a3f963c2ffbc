"""The episodic natural actor-critic (eNAC, §2.3.2; Peters & Schaal 2008) with sample reuse by
(truncated) trajectory importance weights: TIW-eNAC of §4.3.2 (Wawrzynski 2009, w = min{w, 2}).

**The regression.** For each episode n let ψₙ = Σₜ ∇θ log π(aₜⁿ|sₜⁿ; θ) ∈ ℝᵖ be its summed score
(θ = (M, σ), p = ℓk + k; the vector is [vec(∇M), ∇σ], M row-major as in ``docs/DESIGN.md``).
eNAC fits the returns by the compatible function approximation plus a constant,

    Rₙ ≈ ψₙᵀ g + J,

by least squares, here weighted by the importance weights wₙ (truncated before, in log space):

    (g, J) = argmin Σₙ wₙ (Rₙ − ψₙᵀ g − J)².

Its normal equations are [Σ w ψψᵀ, Σ w ψ; Σ w ψᵀ, Σ w] [g; J] = [Σ w ψ R; Σ w R]. We solve them in
the equivalent centred form: with s = w/Σw, ψ̄ = Σ sₙψₙ and R̄ = Σ sₙRₙ,

    C g = c,   C = Σ sₙ (ψₙ − ψ̄)(ψₙ − ψ̄)ᵀ,   c = Σ sₙ (ψₙ − ψ̄)(Rₙ − R̄),   J = R̄ − ψ̄ᵀ g,

which is the same solution (eliminate J from the second row) and avoids the badly scaled joint
system. In expectation on-policy E[ψ] = 0, so C → F = E[ψψᵀ] (the Fisher matrix of the trajectory
distribution, §2.3.2) and c → ∇θJ (Eq. 2.2 with any constant baseline): g → F⁻¹∇θJ, the natural
gradient, and J → J(θ). Peters & Schaal's eNAC writes the same least-squares solution through
F̂, the vanilla gradient and the eligibility mean (their Table 1); the thesis' §2.3.2 gives
F̂ = 1/N Σ ∇ log p(hₙ) ∇ log p(hₙ)ᵀ with ∇ log p(h) = Σₜ ∇θ log π(aₜ|sₜ), which is why ψ is the
*undiscounted* sum of scores here (some implementations discount the scores by γᵗ instead).

**Singular systems** (a choice the thesis does not make): with N < p + 1 records (the first
iteration of mountain car: N = 10, p + 1 = 14), or collinear features, C is singular. We add a
ridge scaled to C, C + λ (tr C / p) I with λ = ``ridge`` (1e-6 by default), and solve by Cholesky.
For a well-posed system this moves g by O(λ) relatively; for a singular one it returns, up to
O(λ), the minimum-norm least-squares solution (the pseudo-inverse, what e.g. the ``mips`` eNAC
falls back to). Only g is penalised, never the constant J. Where C = 0 (N = 1, or all ψ equal) or
all returns are equal, g = 0 exactly (no step, see :func:`pgpe_rl.estimators.normalized_step_size`).

**Episodes that end early** (``env=gym``): ψₙ sums the scores of the Lₙ steps taken. It comes from
the trajectory statistics (G, B, A) of those steps and Lₙ (:func:`statistics_enac_gradient`,
ψₙ = [vec((B − GM)/σ²), (Q − Lₙσ²)/σ³] of :mod:`pgpe_rl.estimators.reinforce`); the regression is
the same.
"""

from __future__ import annotations

import torch

from pgpe_rl.estimators._checks import check_finite, check_log_weights, check_returns
from pgpe_rl.estimators.importance import truncate_log_weights
from pgpe_rl.estimators.reinforce import PolicyGradient, _validate, statistics_terms, trajectory_scores

__all__ = ["DEFAULT_RIDGE", "flat_trajectory_scores", "enac_regression", "enac_gradient", "statistics_enac_gradient"]

#: λ of the relative ridge λ (tr C / p) I on the eNAC system (see the module docstring).
DEFAULT_RIDGE = 1e-6


def flat_trajectory_scores(
    action: torch.Tensor, features: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor
) -> torch.Tensor:
    """ψₙ = Σₜ ∇θ log π(aₜⁿ|sₜⁿ; M, σ) as one vector per episode, [vec(∇M) (row-major), ∇σ].

    Returns:
        ``[*B, N, ℓk + k]``.
    """
    s_mu, s_sigma = trajectory_scores(action, features, mu, sigma)
    return torch.cat([s_mu.flatten(-2), s_sigma], dim=-1)


def _normalized_weights(log_weights: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    """s = w / Σw from log-weights (softmax); uniform without weights or where all are −inf."""
    if log_weights is None:
        return torch.full_like(like, 1.0 / like.shape[-1])
    dead = torch.isneginf(log_weights).all(-1, keepdim=True)
    return torch.softmax(torch.where(dead, torch.zeros_like(log_weights), log_weights), dim=-1)


def enac_regression(
    scores: torch.Tensor,
    returns: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    ridge: float = DEFAULT_RIDGE,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted least squares of Rₙ on [ψₙ, 1] (eNAC, §2.3.2; Peters & Schaal 2008).

    (g, J) = argmin Σₙ wₙ (Rₙ − ψₙᵀg − J)², solved in centred form with the relative ridge of
    the module docstring.

    Args:
        scores: ψ, ``[*B, N, p]``.
        returns: ``[*B, N]``.
        log_weights: log wₙ ``[*B, N]`` (may hold −inf: excluded records) or ``None`` (w ≡ 1).
        ridge: λ ≥ 0 (0: plain solve, which fails on a singular system).

    Returns:
        ``(g [*B, p], J [*B])``: the natural-gradient estimate and the fitted constant (the
        baseline of eNAC, an estimate of J(θ)).
    """
    if scores.ndim < 2 or returns.shape != scores.shape[:-1]:
        raise ValueError(
            f"scores must have shape [*B, N, p] and returns [*B, N]; got {tuple(scores.shape)} and {tuple(returns.shape)}"
        )
    n, p = scores.shape[-2:]
    if n == 0:
        raise ValueError("no records (N = 0)")
    if not ridge >= 0:
        raise ValueError(f"ridge must be ≥ 0; got {ridge!r}")
    check_finite("scores", scores)
    check_finite("returns", returns)
    if log_weights is not None:
        check_log_weights(log_weights, returns.shape[:-1], n)
    s = _normalized_weights(log_weights, returns)  # [*B, N]
    # Centre the returns on the first one first, so that equal returns give c = 0 exactly.
    r = returns - returns[..., :1]
    psi_bar = (s[..., None] * scores).sum(-2)  # [*B, p]
    r_bar = (s * r).sum(-1)  # [*B]
    dpsi = scores - psi_bar.unsqueeze(-2)
    dr = r - r_bar[..., None]
    cov = (dpsi * s[..., None]).transpose(-1, -2) @ dpsi  # [*B, p, p]
    rhs = ((s * dr)[..., None] * dpsi).sum(-2)  # [*B, p]
    scale = torch.diagonal(cov, dim1=-2, dim2=-1).sum(-1) / p  # tr C / p, [*B]
    live = scale > 0
    lam = ridge * torch.where(live, scale, torch.ones_like(scale))
    eye = torch.eye(p, dtype=scores.dtype, device=scores.device)
    system = cov + lam[..., None, None] * eye
    # C = 0: ψ carries no information; solve the identity instead and zero the result.
    system = torch.where(live[..., None, None], system, eye.expand_as(system))
    factor, info = torch.linalg.cholesky_ex(system)
    if bool((info != 0).any()):
        # λ = 0 on a singular C (or a numerically indefinite one): the pseudo-inverse.
        g = (torch.linalg.pinv(system, hermitian=True) @ rhs.unsqueeze(-1)).squeeze(-1)
    else:
        g = torch.cholesky_solve(rhs.unsqueeze(-1), factor).squeeze(-1)
    g = torch.where(live[..., None], g, torch.zeros_like(g))
    baseline = returns[..., 0] + r_bar - (psi_bar * g).sum(-1)
    return g, baseline


def enac_gradient(
    action: torch.Tensor,
    features: torch.Tensor,
    mu: torch.Tensor,
    sigma: torch.Tensor,
    returns: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    ridge: float = DEFAULT_RIDGE,
) -> tuple[PolicyGradient, torch.Tensor]:
    """The (importance-weighted) eNAC natural gradient of the Gaussian policy (§2.3.2, §4.3.2).

    g = F̂⁻¹ ∇̂θJ from the weighted regression of Rₙ on [Σₜ ∇θ log π(aₜⁿ|sₜⁿ), 1]
    (:func:`enac_regression`). TIW-eNAC passes truncated trajectory log-weights
    min{log w, log 2} (:func:`~pgpe_rl.estimators.trajectory_log_weights`,
    :func:`~pgpe_rl.estimators.truncate_log_weights`); the step is then
    θ ← θ + ε g/‖g‖ (the thesis' rule, :class:`pgpe_rl.optim.NormalizedGradientAscent`).

    Args:
        action, features, mu, sigma: as :func:`~pgpe_rl.estimators.reinforce_gradient`.
        returns: ``[*B, N]``.
        log_weights: ``[*B, N]`` or ``None``.
        ridge: see :func:`enac_regression`.

    Returns:
        ``(g as a PolicyGradient (mu [*B, ℓ, k], sigma [*B, k]), J [*B])``.
    """
    _validate(action, features, mu, sigma, returns)
    ell, k = mu.shape[-2:]
    g, baseline = enac_regression(flat_trajectory_scores(action, features, mu, sigma), returns, log_weights, ridge)
    return PolicyGradient(g[..., : ell * k].unflatten(-1, (ell, k)), g[..., ell * k :]), baseline


def statistics_enac_gradient(
    stats,
    steps: int | torch.Tensor,
    mu: torch.Tensor,
    sigma: torch.Tensor,
    returns: torch.Tensor,
    sample_log_prob: torch.Tensor | None = None,
    truncation: float | None = None,
    ridge: float = DEFAULT_RIDGE,
) -> tuple[PolicyGradient, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """:func:`enac_gradient` from the trajectory statistics (§2.3.2, §4.3.2): for episodes that
    end early, ψₙ = Σ_{t<Lₙ} ∇θ log π(aₜⁿ|sₜⁿ) from (G, B, A) of the steps taken and Lₙ, and the
    trajectory log-weights Σ_{t<Lₙ} log π(aₜ|sₜ; θ) − ``sample_log_prob``, truncated at log c.

    Args:
        stats: (G, B, A) of :func:`~pgpe_rl.estimators.reinforce.trajectory_statistics` over the
            steps taken.
        steps: T, or T per trajectory ``[*B, N]`` (an integer tensor).
        mu, sigma, returns: as :func:`enac_gradient`.
        sample_log_prob: Σ_{t<Lₙ} log π(aₜ|sₜ; θ′) ``[*B, N]`` for importance weights, or ``None``
            (w ≡ 1).
        truncation: c of w ← min{w, c} (TIW-eNAC: 2), or ``None``.
        ridge: see :func:`enac_regression`.

    Returns:
        ``(g, J, log_weights or None, truncated or None)``: g as a PolicyGradient, J ``[*B]``, the
        (truncated) log-weights and which were truncated ``[*B, N]``.
    """
    ell, k = mu.shape[-2:]
    terms = statistics_terms(stats, steps, mu, sigma, sample_log_prob)
    check_returns(returns, mu.shape[:-2], terms.log_prob.shape[-1])
    log_w = truncated = None
    if terms.log_weights is not None:
        log_w, truncated = truncate_log_weights(terms.log_weights, truncation)
    scores = torch.cat([terms.score_mu.flatten(-2), terms.score_sigma], dim=-1)
    g, baseline = enac_regression(scores, returns, log_w, ridge)
    return PolicyGradient(g[..., : ell * k].unflatten(-1, (ell, k)), g[..., ell * k :]), baseline, log_w, truncated
