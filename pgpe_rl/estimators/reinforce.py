"""REINFORCE with a Gaussian policy (Eq. 2.2), its optimal baseline (§3.3.1, Peters & Schaal
2006), and importance-weighted REINFORCE with trajectory weights (§4.3.2, Meuleau et al. 2001).

The policy is π(a|s; M, σ) = N(a; Mᵀφ(s), diag σ²). Shapes (``docs/DESIGN.md``): actions
``[*B, N, T, k]``, features ``[*B, N, T, ℓ]``, returns ``[*B, N]``, M ``[*B, ℓ, k]``, σ ``[*B, k]``.

Two forms of the same quantities. The *trajectory* form (:func:`trajectory_scores`,
:func:`trajectory_log_weights`, :func:`reinforce_optimal_baseline`) reads the T steps of every
trajectory, O(T·ℓ·k) per trajectory and call. The *statistics* form (``statistics_*``) reads
three sums per trajectory that do not depend on θ = (M, σ) (:func:`trajectory_statistics`),
G = Σₜ φₜφₜᵀ ``[ℓ, ℓ]``, B = Σₜ φₜaₜᵀ ``[ℓ, k]``, A = Σₜ aₜ⊙aₜ ``[k]``, and T: with the
residual sums Qⱼ = Σₜ (aₜⱼ − Mⱼᵀφₜ)² = Aⱼ − 2MⱼᵀBⱼ + MⱼᵀGMⱼ (Mⱼ the j-th column of M),

    Σₜ log π(aₜ|sₜ) = Σⱼ [−Qⱼ/(2σⱼ²) − T log σⱼ] − T·k·log(2π)/2,
    Σₜ ∇M log π = (B − GM)/σ²,     Σₜ ∇σ log π = (Q − Tσ²)/σ³,

O(ℓ²·k) per trajectory and call, once the sums are stored with the trajectory. With all data
reused (IW-REINFORCE-OB, §4.3.2) θ changes every iteration and the trajectories do not, so the
sums are computed once per trajectory (``pgpe_rl.collectors.gaussian_batch``).

Accuracy of the statistics form: Qⱼ is a difference of terms of size Aⱼ ~ T|a|², small against
them when the residuals are (Qⱼ ~ Tσⱼ² on-policy), so its rounding error is ~ε·Aⱼ, not ~ε·Qⱼ.
Keep the sums and the arithmetic in float64. Measured against the trajectory form in float64
on humanoid-like data (ℓ = 18, k = 9, T = 100, |a| ~ 1, |φ| from 0.3 to 3, σ from 0.05, the
floor, to 0.5; on-policy and from behaviour policies off by up to 30 %; 200 trajectories per
case, 27 cases), the worst errors are: Σₜ log π 7e-14 relative, hence the log-weights 6e-11
absolute, i.e. w relative (|log w| up to 1.6·10⁴ off-policy); score_mu 3e-14 and score_sigma
3e-12 relative (norm per trajectory); b* 9e-14 and ∇θĴ 3e-11 relative (self-normalised
weights; in 2 cases one weight holds all the mass and ∇θĴ = 0 in both forms). At σ = 0.05
on-policy Aⱼ/Qⱼ reaches 420; the error grows with it (|a| ~ 3: A/Q ~ 4·10³, log-weights 6e-10,
∇θĴ 6e-10).
``tests/estimators/test_reinforce_statistics.py`` holds these bounds with a margin. (Sums centred
on the behaviour policy's mean, Σₜ φₜ(aₜ − M′ᵀφₜ)ᵀ and Σₜ (aₜ − M′ᵀφₜ)², would cancel ~10²–10³×
less, at the price of tying each record's sums to its M′; not needed at these errors, which are
far below the rounding of the behaviour log π recorded at collection under the default
``env.dtype = float32``, ~10⁻⁷·|Σₜ log π|.)
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from pgpe_rl.estimators._checks import check_finite, check_per_sample, check_returns
from pgpe_rl.estimators.baselines import optimal_constant_baseline, scaled_advantage_coefficients, unscale
from pgpe_rl.estimators.scores import _LOG_SQRT_2PI, policy_log_prob, policy_mean

__all__ = [
    "PolicyGradient",
    "StatisticsTerms",
    "TrajectoryStatistics",
    "statistics_log_prob",
    "statistics_log_weights",
    "statistics_optimal_baseline",
    "statistics_scores",
    "statistics_terms",
    "trajectory_statistics",
    "trajectory_scores",
    "reinforce_coefficients",
    "reinforce_estimate",
    "reinforce_gradient",
    "reinforce_optimal_baseline",
    "scaled_estimate",
    "trajectory_log_weights",
]


class PolicyGradient(NamedTuple):
    """∇θĴ of the Gaussian policy split into its blocks: ``mu [*B, ℓ, k]``, ``sigma [*B, k]``."""

    mu: torch.Tensor
    sigma: torch.Tensor

    def norm(self) -> torch.Tensor:
        """‖∇θĴ‖ over both blocks, per trial: ``[*B]``."""
        return torch.sqrt(self.mu.square().sum((-1, -2)) + self.sigma.square().sum(-1))


def _validate(action, features, mu, sigma, returns=None) -> int:
    if mu.ndim < 2 or sigma.shape != (*mu.shape[:-2], mu.shape[-1]):
        raise ValueError(
            f"mu must have shape [*B, ℓ, k] and sigma [*B, k]; got mu {tuple(mu.shape)}, "
            f"sigma {tuple(sigma.shape)}"
        )
    batch, (ell, k) = mu.shape[:-2], mu.shape[-2:]
    if features.ndim != mu.ndim + 1 or features.shape[:-3] != batch or features.shape[-1] != ell:
        raise ValueError(
            f"features must have shape [*B, N, T, ℓ] = [{', '.join(map(str, batch))}"
            f"{', ' if batch else ''}N, T, {ell}]; got {tuple(features.shape)}"
        )
    if action.shape != (*features.shape[:-1], k):
        raise ValueError(
            f"action must have shape [*B, N, T, k] = {[*features.shape[:-1], k]}; "
            f"got {tuple(action.shape)}"
        )
    if not bool((sigma > 0).all()):
        raise ValueError(f"sigma must be > 0 everywhere; got min {sigma.min().item()!r}")
    for name, x in (("action", action), ("features", features), ("mu", mu), ("sigma", sigma)):
        check_finite(name, x)
    n = features.shape[-3]
    if returns is not None:
        check_returns(returns, batch, n)
    return n


def trajectory_scores(
    action: torch.Tensor, features: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Σₜ ∇θ log π(aₜ|sₜ, θ) per trajectory (the eligibility of Eq. 2.2).

    Returns:
        ``(score_mu [*B, N, ℓ, k], score_sigma [*B, N, k])``: Σₜ φ(sₜ) ((aₜ − Mᵀφ(sₜ))/σ²)ᵀ and
        Σₜ ((aₜ − Mᵀφ(sₜ))² − σ²)/σ³, the sums over t of
        :func:`~pgpe_rl.estimators.scores.policy_score`.

    The sum over t of the outer products is one matmul Φᵀ(resid/σ²) per trajectory, so the
    per-step scores ``[*B, N, T, ℓ, k]`` are never formed: with all previous data reused
    (IW-REINFORCE-OB, 9-DoF reaching: 10 trials × 1200 records × T = 100 × 18 × 9) they would
    take 1.5 GB and most of an update's time.
    """
    sigma = sigma.unsqueeze(-2).unsqueeze(-2)  # [*B, 1, 1, k]
    sigma2 = sigma.square()
    resid = action - policy_mean(features, mu)  # [*B, N, T, k]
    s_mu = features.transpose(-1, -2) @ (resid / sigma2)  # [*B, N, ℓ, k]
    s_sigma = ((resid.square() - sigma2) / (sigma2 * sigma)).sum(-2)
    return s_mu, s_sigma


def reinforce_gradient(
    action: torch.Tensor,
    features: torch.Tensor,
    mu: torch.Tensor,
    sigma: torch.Tensor,
    returns: torch.Tensor,
    baseline: float | torch.Tensor = 0.0,
    log_weights: torch.Tensor | None = None,
) -> PolicyGradient:
    """REINFORCE (Eq. 2.2) with a baseline (§3.3.1) and trajectory importance weights (§4.3.2).

    ∇θĴ = 1/N Σₙ wₙ (R(hⁿ) − b) Σₜ ∇θ log π(aₜⁿ|sₜⁿ, θ).

    Args:
        action, features, mu, sigma: see the module docstring.
        returns: ``[*B, N]``.
        baseline: a float, ``[*B]`` or ``[*B, N]``.
        log_weights: ``[*B, N]`` trajectory log-weights (:func:`trajectory_log_weights`) or
            ``None`` (w ≡ 1).

    Returns:
        :class:`PolicyGradient`.
    """
    n = _validate(action, features, mu, sigma, returns)
    if log_weights is not None:
        check_per_sample("log_weights", log_weights, mu.shape[:-2], n)
    if isinstance(baseline, torch.Tensor) and baseline.ndim > returns.ndim:
        raise ValueError(f"a REINFORCE baseline must be a float, [*B] or [*B, N]; got {tuple(baseline.shape)}")
    g_mu, g_sigma = trajectory_scores(action, features, mu, sigma)
    return reinforce_estimate(g_mu, g_sigma, returns, baseline, log_weights)


def reinforce_estimate(
    score_mu: torch.Tensor,
    score_sigma: torch.Tensor,
    returns: torch.Tensor,
    baseline: float | torch.Tensor = 0.0,
    log_weights: torch.Tensor | None = None,
) -> PolicyGradient:
    """1/N Σₙ wₙ (Rₙ − b) ∇ log p(hⁿ) from the trajectories' scores (Eq. 2.2, §4.3.2): the sum of
    :func:`reinforce_gradient`, in log space to the end.

    Where a weight may leave the floating-point range (|log w| beyond ~700 in float64: a stale
    trajectory of T·k steps, off-policy) the coefficients are exp(m)·ĉ with m the largest
    log-weight of the trial (:func:`~pgpe_rl.estimators.scaled_advantage_coefficients`), and the
    sum is formed on ĉ before it is scaled back: a coordinate is then ±inf with the sign of the
    estimate, never +inf − inf = NaN, as the PGPE estimators are.

    Args:
        score_mu, score_sigma: Σₜ ∇ log π per trajectory, ``[*B, N, ℓ, k]`` and ``[*B, N, k]``
            (:func:`trajectory_scores`, or the statistics form's).
        returns, baseline, log_weights: as :func:`reinforce_gradient`.
    """
    return scaled_estimate(*reinforce_coefficients(returns, baseline, log_weights), score_mu, score_sigma)


def reinforce_coefficients(
    returns: torch.Tensor, baseline: float | torch.Tensor = 0.0, log_weights: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(ĉ ``[*B, N, 1]``, m ``[*B, 1, 1]`` or None) with wₙ(Rₙ − b) = exp(m)·ĉₙ: the plain
    coefficients (m None, their bits as :func:`~pgpe_rl.estimators.advantage_coefficients`'s)
    unless one of them overflows, then scaled by the trial's largest log-weight
    (:func:`~pgpe_rl.estimators.scaled_advantage_coefficients`)."""
    c, _, scale, _ = scaled_advantage_coefficients(returns, baseline, log_weights)
    if scale is not None:
        plain = unscale(c, scale)
        if bool(torch.isfinite(plain).all()):
            return plain, None
    return c, scale


def scaled_estimate(c: torch.Tensor, scale: torch.Tensor | None, score_mu: torch.Tensor, score_sigma: torch.Tensor) -> PolicyGradient:
    """exp(m) · 1/N Σₙ ĉₙ ∇ log p(hⁿ) from :func:`reinforce_coefficients`' (ĉ, m)."""
    g_mu, g_sigma = (c[..., None] * score_mu).mean(-3), (c * score_sigma).mean(-2)
    if scale is not None:
        g_mu, g_sigma = unscale(g_mu, scale), unscale(g_sigma, scale[..., 0])
    return PolicyGradient(g_mu, g_sigma)


def reinforce_optimal_baseline(
    action: torch.Tensor,
    features: torch.Tensor,
    mu: torch.Tensor,
    sigma: torch.Tensor,
    returns: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    leave_one_out: bool = False,
) -> torch.Tensor:
    """The optimal constant baseline for REINFORCE (§3.3.1, Peters & Schaal 2006).

    b* = Σₙ wₙ² Rₙ ‖Σₜ ∇θ log π(aₜ|sₜ)‖² / Σₙ wₙ² ‖Σₜ ∇θ log π(aₜ|sₜ)‖², θ = (M, σ), the
    sample version of E[R ‖Σₜ ∇θ log π‖²] / E[‖Σₜ ∇θ log π‖²] (w ≡ 1 on-policy; with trajectory
    weights for IW-REINFORCE-OB, by the argument of Thm 4.2). Log space as for PGPE.

    Returns:
        ``[*B]``, or ``[*B, N]`` with ``leave_one_out=True``.
    """
    _validate(action, features, mu, sigma, returns)
    g_mu, g_sigma = trajectory_scores(action, features, mu, sigma)
    q = g_mu.square().sum((-1, -2)) + g_sigma.square().sum(-1)
    return optimal_constant_baseline(returns, q, log_weights, leave_one_out)


def trajectory_log_weights(
    action: torch.Tensor,
    features: torch.Tensor,
    mu: torch.Tensor,
    sigma: torch.Tensor,
    sample_log_prob: torch.Tensor,
) -> torch.Tensor:
    """Trajectory importance log-weights for off-policy REINFORCE (§4.3.2).

    log w(h) = Σₜ log π(aₜ|sₜ; θ) − Σₜ log π(aₜ|sₜ; θ′): the transition densities cancel, so
    the weight is the product of per-step policy ratios.

    Args:
        sample_log_prob: Σₜ log π(aₜ|sₜ; θ′) recorded at collection, ``[*B, N]``, computed with
            :func:`pgpe_rl.estimators.scores.policy_log_prob` so that θ′ = θ gives 0 exactly.

    Returns:
        ``[*B, N]``.
    """
    n = _validate(action, features, mu, sigma)
    check_per_sample("sample_log_prob", sample_log_prob, mu.shape[:-2], n)
    check_finite("sample_log_prob", sample_log_prob)
    return policy_log_prob(action, features, mu, sigma).sum(-1) - sample_log_prob


# ---------------------------------------------------------------- the statistics form


class TrajectoryStatistics(NamedTuple):
    """The per-trajectory sums that fix every term of Eq. 2.2 for any θ = (M, σ):
    ``gram`` G = Σₜ φₜφₜᵀ ``[*B, N, ℓ, ℓ]``, ``features_action`` B = Σₜ φₜaₜᵀ ``[*B, N, ℓ, k]``,
    ``action_sq`` A = Σₜ aₜ⊙aₜ ``[*B, N, k]``."""

    gram: torch.Tensor
    features_action: torch.Tensor
    action_sq: torch.Tensor


class StatisticsTerms(NamedTuple):
    """What the REINFORCE family needs per trajectory, from :func:`statistics_terms`:
    ``log_prob`` Σₜ log π(aₜ|sₜ) ``[*B, N]``, ``score_mu`` ``[*B, N, ℓ, k]``, ``score_sigma``
    ``[*B, N, k]`` (as :func:`trajectory_scores`), and ``log_weights`` ``[*B, N]`` (§4.3.2, as
    :func:`trajectory_log_weights`) or ``None`` when no behaviour log-likelihood was given."""

    log_prob: torch.Tensor
    score_mu: torch.Tensor
    score_sigma: torch.Tensor
    log_weights: torch.Tensor | None = None


def trajectory_statistics(action: torch.Tensor, features: torch.Tensor) -> TrajectoryStatistics:
    """The sufficient statistics of a trajectory for the Gaussian policy (§2.3.1, Eq. 2.2).

    Args:
        action: ``[*B, N, T, k]``.
        features: ``[*B, N, T, ℓ]``.

    Returns:
        :class:`TrajectoryStatistics` (G, B, A) = (Σₜ φₜφₜᵀ, Σₜ φₜaₜᵀ, Σₜ aₜ⊙aₜ), in the inputs'
        dtype: pass float64 (the module docstring says why).

    G is made exactly symmetric ((G + Gᵀ)/2), so that autograd's derivative of MᵀGM, (G + Gᵀ)M,
    is 2GM to the bit. The sums are matmuls over contiguous copies, so equal inputs give equal
    bits whatever their memory layout.
    """
    if features.ndim < 3 or action.ndim != features.ndim or action.shape[:-1] != features.shape[:-1]:
        raise ValueError(
            f"action [*B, N, T, k] and features [*B, N, T, ℓ] must agree on [*B, N, T]; got action "
            f"{tuple(action.shape)}, features {tuple(features.shape)}"
        )
    check_finite("action", action)
    check_finite("features", features)
    features, action = features.contiguous(), action.contiguous()
    ft = features.transpose(-1, -2)
    gram = ft @ features
    gram = 0.5 * (gram + gram.transpose(-1, -2))
    return TrajectoryStatistics(gram, ft @ action, action.square().sum(-2))


def _check_finite_fast(name: str, x: torch.Tensor) -> None:
    """:func:`check_finite` for large inputs read every call: one sum first, since a finite sum
    means every entry is finite (NaN and ±inf propagate); only a non-finite sum (a bad entry, or an
    overflow of finite ones) pays for the elementwise check. ``isfinite`` over the statistics was
    40 % of the statistics path's time."""
    if not bool(torch.isfinite(x.sum())):
        check_finite(name, x)


def check_steps(steps, batch: torch.Size, n: int) -> None:
    """T: an int ≥ 1, or T per trajectory, an integer tensor ``[*B, N]`` of entries ≥ 1 (episodes
    that end early)."""
    if isinstance(steps, torch.Tensor):
        if steps.shape != (*batch, n) or steps.dtype.is_floating_point or steps.dtype == torch.bool:
            raise ValueError(f"steps (T per trajectory) must be an integer tensor of shape [*B, N] = {[*batch, n]}; "
                             f"got {steps.dtype} {tuple(steps.shape)}")
        if not bool((steps >= 1).all()):
            raise ValueError(f"steps (T per trajectory) must be >= 1; got min {int(steps.min())}")
    elif isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps (T) must be an int >= 1 or an integer tensor [*B, N]; got {steps!r}")


def check_statistics_shapes(stats, steps, batch: torch.Size, ell: int, k: int) -> int:
    """(G ``[*B, N, ℓ, ℓ]``, B ``[*B, N, ℓ, k]``, A ``[*B, N, k]``) and T (:func:`check_steps`);
    returns N."""
    if len(stats) != 3:
        raise ValueError(f"stats must be (gram, features_action, action_sq); got {len(stats)} entries")
    gram, fa, asq = stats
    lead = ", ".join(map(str, batch)) + (", " if batch else "")
    if gram.ndim != len(batch) + 3 or gram.shape[:-3] != batch or gram.shape[-2:] != (ell, ell):
        raise ValueError(f"gram must have shape [*B, N, ℓ, ℓ] = [{lead}N, {ell}, {ell}]; got {tuple(gram.shape)}")
    n = gram.shape[-3]
    if fa.shape != (*batch, n, ell, k):
        raise ValueError(f"features_action must have shape [*B, N, ℓ, k] = {[*batch, n, ell, k]}; got {tuple(fa.shape)}")
    if asq.shape != (*batch, n, k):
        raise ValueError(f"action_sq must have shape [*B, N, k] = {[*batch, n, k]}; got {tuple(asq.shape)}")
    check_steps(steps, batch, n)
    return n


def check_statistics_finite(stats) -> None:
    """Every entry of (G, B, A) finite, named on failure (one sum per array when they are)."""
    for name, x in zip(("gram", "features_action", "action_sq"), stats):
        _check_finite_fast(name, x)


def _validate_statistics(stats, steps, mu, sigma, returns=None) -> int:
    if mu.ndim < 2 or sigma.shape != (*mu.shape[:-2], mu.shape[-1]):
        raise ValueError(
            f"mu must have shape [*B, ℓ, k] and sigma [*B, k]; got mu {tuple(mu.shape)}, "
            f"sigma {tuple(sigma.shape)}"
        )
    batch = mu.shape[:-2]
    n = check_statistics_shapes(stats, steps, batch, *mu.shape[-2:])
    if not bool((sigma > 0).all()):
        raise ValueError(f"sigma must be > 0 everywhere; got min {sigma.min().item()!r}")
    check_statistics_finite(stats)
    check_finite("mu", mu)
    check_finite("sigma", sigma)
    if returns is not None:
        check_returns(returns, batch, n)
    return n


def _terms(stats, steps: int | torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor) -> StatisticsTerms:
    gram, fa, asq = stats
    t_n = steps  # per-trajectory T [*B, N]: [*B, N, 1] against the k columns
    if isinstance(steps, torch.Tensor):
        steps = steps.to(mu.dtype)
        t_n = steps.unsqueeze(-1)
    mu_n = mu.unsqueeze(-3)  # [*B, 1, ℓ, k]
    resid_cross = fa - gram @ mu_n  # Σₜ φₜ (aₜ − Mᵀφₜ)ᵀ, [*B, N, ℓ, k]
    # Q = A − 2 MᵀB + MᵀGM = A − Mᵀ(B + (B − GM)), per column: [*B, N, k]
    q = asq - (mu_n * (fa + resid_cross)).sum(-2)
    sigma_n = sigma.unsqueeze(-2)  # [*B, 1, k]
    sigma2 = sigma_n.square()
    log_prob = (-0.5 * q / sigma2 - t_n * sigma_n.log()).sum(-1) - steps * mu.shape[-1] * _LOG_SQRT_2PI
    return StatisticsTerms(log_prob, resid_cross / sigma2.unsqueeze(-2), (q - t_n * sigma2) / (sigma2 * sigma_n))


def statistics_terms(
    stats: TrajectoryStatistics | tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    steps: int,
    mu: torch.Tensor,
    sigma: torch.Tensor,
    sample_log_prob: torch.Tensor | None = None,
) -> StatisticsTerms:
    """Σₜ log π(aₜ|sₜ; M, σ), the eligibility Σₜ ∇θ log π of Eq. 2.2 and the trajectory
    log-weights of §4.3.2 per trajectory, from its statistics (§2.3.1; the module docstring gives
    the formulas), in one pass of O(ℓ²·k).

    Args:
        stats: (G, B, A) of :func:`trajectory_statistics`.
        steps: T, the steps every trajectory has, or T per trajectory ``[*B, N]`` (an integer
            tensor: episodes that end early, their steps after the end zero in the statistics'
            inputs, so that the sums run over the steps taken).
        mu, sigma: see the module docstring.
        sample_log_prob: Σₜ log π(aₜ|sₜ; θ′) ``[*B, N]`` for the log-weights, or ``None``.

    Returns:
        :class:`StatisticsTerms`, equal to ``policy_log_prob(...).sum(-1)``,
        :func:`trajectory_scores` and :func:`trajectory_log_weights` up to rounding,
        differentiable in (M, σ) with ∇M log_prob = score_mu and ∇σ log_prob = score_sigma.
    """
    n = _validate_statistics(stats, steps, mu, sigma)
    if sample_log_prob is not None:
        check_per_sample("sample_log_prob", sample_log_prob, mu.shape[:-2], n)
        check_finite("sample_log_prob", sample_log_prob)
    t = _terms(stats, steps, mu, sigma)
    return t if sample_log_prob is None else t._replace(log_weights=t.log_prob - sample_log_prob)


def statistics_log_prob(stats, steps: int, mu: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Σₜ log π(aₜ|sₜ; M, σ) = Σⱼ [−Qⱼ/(2σⱼ²) − T log σⱼ] − T·k·log(2π)/2 (§2.3.1), ``[*B, N]``,
    from the statistics (:func:`statistics_terms`)."""
    return statistics_terms(stats, steps, mu, sigma).log_prob


def statistics_scores(stats, steps: int, mu: torch.Tensor, sigma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Σₜ ∇θ log π (the eligibility of Eq. 2.2) from the statistics: ``(score_mu [*B, N, ℓ, k],
    score_sigma [*B, N, k])`` = ((B − GM)/σ², (Q − Tσ²)/σ³), as :func:`trajectory_scores`."""
    t = statistics_terms(stats, steps, mu, sigma)
    return t.score_mu, t.score_sigma


def statistics_log_weights(
    stats, steps: int, mu: torch.Tensor, sigma: torch.Tensor, sample_log_prob: torch.Tensor
) -> torch.Tensor:
    """Trajectory importance log-weights (§4.3.2) from the statistics, as
    :func:`trajectory_log_weights`: log w(h) = Σₜ log π(aₜ|sₜ; θ) − ``sample_log_prob``, ``[*B, N]``.

    θ′ = θ gives 0 up to the rounding of the statistics form (the module docstring), not exactly:
    ``sample_log_prob`` is recorded by the trajectory form.
    """
    return statistics_terms(stats, steps, mu, sigma, sample_log_prob).log_weights


def statistics_optimal_baseline(
    stats,
    steps: int,
    mu: torch.Tensor,
    sigma: torch.Tensor,
    returns: torch.Tensor,
    log_weights: torch.Tensor | None = None,
    leave_one_out: bool = False,
) -> torch.Tensor:
    """The optimal constant baseline for REINFORCE (§3.3.1, Peters & Schaal 2006) from the
    statistics, as :func:`reinforce_optimal_baseline`: b* = Σₙ wₙ² Rₙ ‖Σₜ ∇θ log π‖² /
    Σₙ wₙ² ‖Σₜ ∇θ log π‖².

    Returns:
        ``[*B]``, or ``[*B, N]`` with ``leave_one_out=True``.
    """
    n = _validate_statistics(stats, steps, mu, sigma, returns)
    if log_weights is not None:
        check_per_sample("log_weights", log_weights, mu.shape[:-2], n)
    t = _terms(stats, steps, mu, sigma)
    q = t.score_mu.square().sum((-1, -2)) + t.score_sigma.square().sum(-1)
    return optimal_constant_baseline(returns, q, log_weights, leave_one_out)
