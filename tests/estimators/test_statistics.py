"""Monte-Carlo checks of bias and variance on problems with a closed-form gradient and closed-form
optimal baselines.

PGPE problem: R(θ) = −‖θ − θ*‖² + ν, ν ~ N(0, 0.5²), θ ~ N(η, diag τ²), so
J(η, τ) = −‖η − θ*‖² − Σᵢ τᵢ² and ∇η J = −2(η − θ*), ∇τ J = −2τ. Its optimal baselines have
closed forms (population values, computed here by exact Gauss–Hermite quadrature of the 1-D
moments, :func:`_population_baselines`, and checked against the hand-derived on-policy formulas
in :func:`test_population_baselines_match_the_hand_derived_formulas`):

* Thm 3.4, one b* for all of ρ: b* = −S − 10d/(3B), S = Σ(δᵢ² + τᵢ²) = −E[R], B = Σ τᵢ⁻²;
* per coordinate: bᵢ^η = −S − 2τᵢ², bᵢ^τ = −S − 4τᵢ²; per block: b^η = −S − 2d/B, b^τ = −S − 4d/B;
* symmetric sampling (τ block, pair means): b^τ again, per coordinate −S − 4τᵢ²;
* Thm 4.2 (samples from ρ′): E_ρ′[w² g] ∝ E_p̃[g] with p̃ ∝ p²/q Gaussian, so b* is the Thm 3.4
  ratio under p̃, with the scores still those of ρ.

REINFORCE problem: T steps with feature φ = 1 and a ~ N(μ, σ²), R = −Σₜ (aₜ − a*)², so
J = −T((μ − a*)² + σ²), ∇μ J = −2T(μ − a*), ∇σ J = −2Tσ, and Peters & Schaal's b* = E[R] − 10σ²/3
(on-policy; under a behaviour policy the same tilt as Thm 4.2, per step).

The statistical tests exercise the library's own baselines (never a b* computed in the test):
each library b̂ is checked against its closed form (a wrong formula, a dropped b*, w instead of
w², ‖f‖ instead of ‖f‖², a missing block all fail there), and the variance of each OB estimator
with the library's baseline is checked to be near the variance with the population b*.

Each check draws M independent estimates (one per batched trial), each from N samples, and
compares the Monte-Carlo mean with the truth in units of its standard error. Seeds are fixed;
every threshold is K_SE = 4 standard errors or a ratio set from the distribution of the
statistic over 20 seeds (``scripts/measure_statistics.py``; numbers in docs/testing.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pgpe_rl.estimators import (
    excess_variance,
    expected_sq_score_norm,
    hyper_log_prob,
    hyper_score,
    iw_pgpe_gradient,
    iw_pgpe_ob_gradient,
    log_importance_weights,
    mixture_log_prob,
    moving_average_baseline,
    pgpe_gradient,
    pgpe_optimal_baseline,
    pgpe_optimal_baseline_blockwise,
    pgpe_optimal_baseline_per_coordinate,
    policy_log_prob,
    reinforce_gradient,
    reinforce_optimal_baseline,
    symmetric_optimal_baseline,
    symmetric_pgpe_gradient,
    trajectory_log_weights,
)

pytestmark = pytest.mark.statistical

D64 = torch.float64
K_SE = 4.0  # "within 4 standard errors"
THETA_STAR = torch.tensor([0.7, -0.3, 1.0], dtype=D64)
ETA = torch.tensor([0.0, 0.4, -0.5], dtype=D64)
TAU = torch.tensor([1.0, 0.5, 2.0], dtype=D64)
TRUE_GRAD = torch.cat([-2 * (ETA - THETA_STAR), -2 * TAU])


def _returns(theta: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    noise = 0.5 * torch.randn(theta.shape[:-1], generator=gen, dtype=D64)
    return -(theta - THETA_STAR).square().sum(-1) + noise


# --- closed-form (population) optimal baselines ------------------------------------------------
# Probabilists' Gauss–Hermite rule: Σ wₖ h(xₖ) = E[h(Z)], Z ~ N(0, 1), exact for polynomials of
# degree < 60; every moment below is a polynomial of degree ≤ 6 in θ.
_GH_X, _GH_W = (torch.tensor(a, dtype=D64) for a in np.polynomial.hermite_e.hermegauss(30))
_GH_W = _GH_W / math.sqrt(2 * math.pi)


def _tilted(eta, tau, eta_p, tau_p):
    """(m, s) of the Gaussian p̃ ∝ p(θ|ρ)²/p(θ|ρ′), per coordinate: E_ρ′[w² g] = E_ρ′[w²] E_p̃[g]."""
    s2 = 1.0 / (2.0 / tau.square() - 1.0 / tau_p.square())
    return s2 * (2.0 * eta / tau.square() - eta_p / tau_p.square()), s2.sqrt()


def _population_baselines(m=ETA, s=TAU, eta=ETA, tau=TAU) -> dict[str, torch.Tensor]:
    """Population b* = E[R q]/E[q] with θᵢ ~ N(mᵢ, sᵢ²) independent and the scores of ρ = (η, τ),
    for q = ‖f‖² (``scalar``), fᵢ² (``per_eta``, ``per_tau``), ‖f_η‖², ‖f_τ‖² (``block_*``).
    R = −Σⱼ (θⱼ − θⱼ*)² + ν: E[R gᵢ(θᵢ)] = −E[(θᵢ − θᵢ*)² gᵢ] − Σ_{j≠i} E[(θⱼ − θⱼ*)²] E[gᵢ]."""
    theta = m[:, None] + s[:, None] * _GH_X  # [d, K] nodes per coordinate
    z = (theta - eta[:, None]) / tau[:, None]
    f2 = {"eta": (z / tau[:, None]).square(), "tau": ((z.square() - 1) / tau[:, None]).square()}
    sq = (theta - THETA_STAR[:, None]).square()
    e = lambda v: (v * _GH_W).sum(-1)  # noqa: E731
    e_sq = e(sq)
    num = {k: -(e(sq * v) + (e_sq.sum() - e_sq) * e(v)) for k, v in f2.items()}  # E[R fᵢ²], [d]
    den = {k: e(v) for k, v in f2.items()}  # E[fᵢ²], [d]
    return {
        "scalar": (num["eta"].sum() + num["tau"].sum()) / (den["eta"].sum() + den["tau"].sum()),
        "per_eta": num["eta"] / den["eta"], "per_tau": num["tau"] / den["tau"],
        "block_eta": num["eta"].sum() / den["eta"].sum(), "block_tau": num["tau"].sum() / den["tau"].sum(),
    }


def _iw_population_baselines(which: str) -> dict[str, torch.Tensor]:
    return _population_baselines(*_tilted(ETA, TAU, *REUSE[which]))


# REINFORCE problem
T_STEPS, A_STAR = 5, 0.8
MU, SIGMA = torch.tensor([[0.2]], dtype=D64), torch.tensor([0.6], dtype=D64)
TRUE_POLICY_GRAD = torch.tensor([-2 * T_STEPS * (0.2 - A_STAR), -2 * T_STEPS * 0.6], dtype=D64)
BEHAVIOUR = (torch.tensor([[0.35]], dtype=D64), torch.tensor([0.7], dtype=D64))


def _reinforce_population_baseline(m: float, s: float) -> torch.Tensor:
    """Peters & Schaal's b* = E[R q]/E[q], q = ‖Σₜ ∇ log π‖² = ((Σ zₜ)² + (Σ (zₜ² − 1))²)/σ², with the
    T actions i.i.d. N(m, s²) (the policy's own, or the tilted p̃ ∝ π²/π′ of a behaviour policy)."""
    mu, sigma, t = MU.item(), SIGMA.item(), T_STEPS
    a = m + s * _GH_X
    z = (a - mu) / sigma
    h = -(a - A_STAR).square()  # R = Σₜ h(aₜ)
    e = lambda v: (v * _GH_W).sum()  # noqa: E731

    def sq_sum(g):  # E[(Σₜ g)²] and E[R (Σₜ g)²] for i.i.d. steps
        e2 = t * e(g * g) + t * (t - 1) * e(g) ** 2
        r2 = (t * e(h * g * g) + t * (t - 1) * (e(h) * e(g * g) + 2 * e(h * g) * e(g))
              + t * (t - 1) * (t - 2) * e(h) * e(g) ** 2)
        return e2, r2

    (ea, ra), (eb, rb) = sq_sum(z), sq_sum(z.square() - 1)
    return (ra + rb) / (ea + eb)


def _reinforce_iw_population_baseline() -> torch.Tensor:
    mu_p, sigma_p = (x.item() for x in BEHAVIOUR)
    mu, sigma = MU.item(), SIGMA.item()
    s2 = 1.0 / (2.0 / sigma**2 - 1.0 / sigma_p**2)
    return _reinforce_population_baseline(s2 * (2.0 * mu / sigma**2 - mu_p / sigma_p**2), math.sqrt(s2))


def test_population_baselines_match_the_hand_derived_formulas():
    """The quadrature reproduces the closed forms derived by hand (module docstring), and the
    tilted measure of ρ′ = ρ is ρ itself."""
    s = ((ETA - THETA_STAR).square() + TAU.square()).sum()
    b, d = TAU.pow(-2).sum(), ETA.numel()
    pop = _population_baselines()
    torch.testing.assert_close(pop["scalar"], -s - 10 * d / (3 * b))
    torch.testing.assert_close(pop["per_eta"], -s - 2 * TAU.square())
    torch.testing.assert_close(pop["per_tau"], -s - 4 * TAU.square())
    torch.testing.assert_close(pop["block_eta"], -s - 2 * d / b)
    torch.testing.assert_close(pop["block_tau"], -s - 4 * d / b)
    m, sd = _tilted(ETA, TAU, ETA, TAU)
    torch.testing.assert_close((m, sd), (ETA, TAU))
    delta, var = MU.item() - A_STAR, SIGMA.item() ** 2
    torch.testing.assert_close(_reinforce_population_baseline(MU.item(), SIGMA.item()),
                               torch.tensor(-T_STEPS * (delta**2 + var) - 10 * var / 3, dtype=D64))


def _draw(gen, m, n, eta=ETA, tau=TAU):
    theta = eta + tau * torch.randn(m, n, eta.numel(), generator=gen, dtype=D64)
    return theta, _returns(theta, gen), eta.expand(m, -1), tau.expand(m, -1)


def _z(estimates: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    se = estimates.std(0) / estimates.shape[0] ** 0.5
    return (estimates.mean(0) - truth).abs() / se


def _flat(g) -> torch.Tensor:
    return torch.cat([g[0], g[1]], -1)


def _symmetric_draw(gen, m, p):
    eps = TAU * torch.randn(m, p, 3, generator=gen, dtype=D64)
    theta = torch.cat([ETA + eps, ETA - eps], -2)
    return theta, _returns(theta, gen), ETA.expand(m, -1), TAU.expand(m, -1)


# Two sampling distributions ρ′ ≠ ρ: one wider than ρ (the usual reuse case, weights bounded
# above), one narrower and shifted (chosen so that swapped weights q/p would be caught: with
# them the mean is > 100 SE off, while with p/q it is within 4).
REUSE = {
    "wider": (torch.tensor([0.3, 0.0, -0.2], dtype=D64), torch.tensor([1.2, 0.7, 2.2], dtype=D64)),
    "narrower": (ETA + 0.5, 0.9 * TAU),
}


def _reused(gen, m, n, which="wider"):
    """Samples from ρ′ ≠ ρ with their recorded log-densities."""
    eta_p, tau_p = REUSE[which]
    theta = eta_p + tau_p * torch.randn(m, n, 3, generator=gen, dtype=D64)
    log_q = hyper_log_prob(theta, eta_p.expand(m, -1), tau_p.expand(m, -1))
    return theta, _returns(theta, gen), ETA.expand(m, -1), TAU.expand(m, -1), log_q


def _episodes(gen, m, n, mu, sigma):
    features = torch.ones(m, n, T_STEPS, 1, dtype=D64)
    action = mu[0, 0] + sigma[0] * torch.randn(m, n, T_STEPS, 1, generator=gen, dtype=D64)
    returns = -(action[..., 0] - A_STAR).square().sum(-1)
    return action, features, returns


def _rflat(g) -> torch.Tensor:
    return torch.cat([g.mu.flatten(-2), g.sigma], -1)


# --- the library's optimal baselines converge to their closed forms -------------------------------
# M_B trials of N_B samples: the plug-in ratio estimator's O(1/N) bias is ~√(M_B/N_B) = 0.05 of the
# standard error of the mean over trials, so |mean − b*|/SE is ~|N(0, 1)|.
M_B, N_B = 50, 20_000


def _baseline_vs_population(gen, variant: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``(library estimates [M_B, k], population values [k])`` for one baseline variant."""
    pop = _population_baselines()
    if variant.startswith("reinforce"):
        behaviour = variant == "reinforce IW"
        mu_s, sigma_s = BEHAVIOUR if behaviour else (MU, SIGMA)
        a, f, r = _episodes(gen, M_B, N_B, mu_s, sigma_s)
        mu, sigma = MU.expand(M_B, 1, 1), SIGMA.expand(M_B, 1)
        lw = None
        if behaviour:
            log_q = policy_log_prob(a, f, mu_s.expand(M_B, 1, 1), sigma_s.expand(M_B, 1)).sum(-1)
            lw = trajectory_log_weights(a, f, mu, sigma, log_q)
        b = reinforce_optimal_baseline(a, f, mu, sigma, r, lw)
        truth = _reinforce_iw_population_baseline() if behaviour else _reinforce_population_baseline(MU.item(), SIGMA.item())
        return b[:, None], truth.reshape(1)
    if variant.startswith("symmetric"):
        theta, r, e, t = _symmetric_draw(gen, M_B, N_B // 2)
        if variant == "symmetric":
            return symmetric_optimal_baseline(theta, r, e, t)[:, None], pop["block_tau"].reshape(1)
        return symmetric_optimal_baseline(theta, r, e, t, per_coordinate=True)[:, 0], pop["per_tau"]
    lw = None
    if variant.startswith("IW"):
        theta, r, e, t, log_q = _reused(gen, M_B, N_B)
        lw = log_importance_weights(theta, e, t, log_q)
        pop = _iw_population_baselines("wider")
    else:
        theta, r, e, t = _draw(gen, M_B, N_B)
    kind = variant.removeprefix("IW ")
    if kind == "scalar":
        return pgpe_optimal_baseline(theta, r, e, t, lw)[:, None], pop["scalar"].reshape(1)
    if kind == "leave-one-out":  # each b₋ₙ estimates b*; their mean over n per trial
        return pgpe_optimal_baseline(theta, r, e, t, lw, leave_one_out=True).mean(-1, keepdim=True), pop["scalar"].reshape(1)
    if kind == "per coordinate":
        be, bt = pgpe_optimal_baseline_per_coordinate(theta, r, e, t, lw)
        return torch.cat([be[:, 0], bt[:, 0]], -1), torch.cat([pop["per_eta"], pop["per_tau"]])
    if kind == "blockwise":
        be, bt = pgpe_optimal_baseline_blockwise(theta, r, e, t, lw)
        return torch.stack([be, bt], -1), torch.stack([pop["block_eta"], pop["block_tau"]])
    if kind == "fused":  # the fused IW-PGPE-OB path (Thm 4.2) returns its b*
        _, b = iw_pgpe_ob_gradient(theta, r, e, t, log_q, method="fused")
        return b[:, None], pop["scalar"].reshape(1)
    raise KeyError(variant)


BASELINE_VARIANTS = [
    "scalar", "leave-one-out", "per coordinate", "blockwise", "symmetric", "symmetric per coordinate",
    "IW scalar", "IW leave-one-out", "IW per coordinate", "IW blockwise", "IW fused",
    "reinforce", "reinforce IW",
]


@pytest.mark.parametrize("variant", BASELINE_VARIANTS)
def test_library_optimal_baseline_converges_to_its_closed_form(gen, variant):
    """Thm 3.4 / Thm 4.2 / Peters & Schaal: the library's b̂ from N_B samples is within K_SE of the
    population b* (over 20 seeds the largest |z| of any variant was 3.3, docs/testing.md, which also
    lists the mutants each variant catches: w instead of w² is 17 SE off, no weights 47 SE)."""
    est, truth = _baseline_vs_population(gen, variant)
    z = _z(est, truth)
    assert (z < K_SE).all(), f"{variant}: |mean b̂ − b*| / SE = {z.tolist()} (b̂ {est.mean(0).tolist()}, b* {truth.tolist()})"


# --- unbiasedness, and the variance of each OB estimator near that with the population b* --------
M, N = 20_000, 10


def _plain(gen):
    theta, r, e, t = _draw(gen, M, N)
    return pgpe_gradient(theta, r, e, t), None


def _moving(gen):
    # the state carried from "earlier iterations": a fixed constant, independent of this batch
    theta, r, e, t = _draw(gen, M, N)
    b, _ = moving_average_baseline(r, torch.full((M,), -4.0, dtype=D64), xi=0.1)
    return pgpe_gradient(theta, r, e, t, b), None


def _ob_loo(gen):
    theta, r, e, t = _draw(gen, M, N)
    ref = pgpe_gradient(theta, r, e, t, _population_baselines()["scalar"].item())
    return pgpe_gradient(theta, r, e, t, pgpe_optimal_baseline(theta, r, e, t, leave_one_out=True)), ref


def _per_coordinate_population(pop):
    return pop["per_eta"].reshape(1, 1, 3), pop["per_tau"].reshape(1, 1, 3)


def _ob_per_coordinate_loo(gen):
    theta, r, e, t = _draw(gen, M, N)
    ref = pgpe_gradient(theta, r, e, t, _per_coordinate_population(_population_baselines()))
    return pgpe_gradient(theta, r, e, t, pgpe_optimal_baseline_per_coordinate(theta, r, e, t, leave_one_out=True)), ref


def _ob_blockwise_loo(gen):
    theta, r, e, t = _draw(gen, M, N)
    pop = _population_baselines()
    ref = pgpe_gradient(theta, r, e, t, (pop["block_eta"].item(), pop["block_tau"].item()))
    return pgpe_gradient(theta, r, e, t, pgpe_optimal_baseline_blockwise(theta, r, e, t, leave_one_out=True)), ref


def _sys_moving(gen):
    theta, r, e, t = _symmetric_draw(gen, M, N // 2)
    p = N // 2
    b, _ = moving_average_baseline(0.5 * (r[:, :p] + r[:, p:]), torch.full((M,), -4.0, dtype=D64), xi=0.1)
    return symmetric_pgpe_gradient(theta, r, e, t, b), None


def _sys_ob_loo(gen, per_coordinate=False):
    theta, r, e, t = _symmetric_draw(gen, M, N // 2)
    pop = _population_baselines()
    ref = symmetric_pgpe_gradient(theta, r, e, t, pop["per_tau"].reshape(1, 1, 3) if per_coordinate else pop["block_tau"].item())
    b = symmetric_optimal_baseline(theta, r, e, t, per_coordinate=per_coordinate, leave_one_out=True)
    return symmetric_pgpe_gradient(theta, r, e, t, b), ref


def _iw(gen, which):
    theta, r, e, t, log_q = _reused(gen, M, N, which)
    return iw_pgpe_gradient(theta, r, e, t, log_q), None


def _iw_ob_loo(gen, which, per_coordinate=False):
    theta, r, e, t, log_q = _reused(gen, M, N, which)
    lw = log_importance_weights(theta, e, t, log_q)
    pop = _iw_population_baselines(which)
    if per_coordinate:
        ref = pgpe_gradient(theta, r, e, t, _per_coordinate_population(pop), lw)
        b = pgpe_optimal_baseline_per_coordinate(theta, r, e, t, lw, leave_one_out=True)
    else:
        ref = pgpe_gradient(theta, r, e, t, pop["scalar"].item(), lw)
        b = pgpe_optimal_baseline(theta, r, e, t, lw, leave_one_out=True)
    return pgpe_gradient(theta, r, e, t, b, lw), ref


# A window of three samplers, as IW-PGPE-OB's reuse holds after three iterations: ρ′ wider, ρ′
# narrower and shifted, and ρ itself, with n_j = 4, 3, 3 of the N = 10 records.
MIXTURE = [REUSE["wider"], REUSE["narrower"], (ETA, TAU)]
MIXTURE_COUNTS = (4, 3, 3)


def _mixture_draw(gen, m, n):
    """Samples from the three samplers of :data:`MIXTURE`, each record's sampler and group
    (iteration) recorded, and log p(θ|ρ′) of its own sampler."""
    groups = torch.repeat_interleave(torch.arange(3), torch.tensor(MIXTURE_COUNTS))
    assert len(groups) == n
    s_eta = torch.stack([MIXTURE[j][0] for j in groups.tolist()]).expand(m, n, 3)
    s_tau = torch.stack([MIXTURE[j][1] for j in groups.tolist()]).expand(m, n, 3)
    theta = s_eta + s_tau * torch.randn(m, n, 3, generator=gen, dtype=D64)
    own = hyper_log_prob(theta.unsqueeze(-2), s_eta, s_tau).squeeze(-1)  # each record under its own ρ′
    return theta, _returns(theta, gen), ETA.expand(m, -1), TAU.expand(m, -1), s_eta, s_tau, groups, own


def _iw_mixture(gen, leave_one_out=False):
    theta, r, e, t, s_eta, s_tau, groups, own = _mixture_draw(gen, M, N)
    log_q = mixture_log_prob(theta, s_eta, s_tau, groups)
    if not leave_one_out:
        return iw_pgpe_gradient(theta, r, e, t, log_q), iw_pgpe_gradient(theta, r, e, t, own)
    lw = log_importance_weights(theta, e, t, log_q)
    b = pgpe_optimal_baseline(theta, r, e, t, lw, leave_one_out=True)
    lw_own = log_importance_weights(theta, e, t, own)
    b_own = pgpe_optimal_baseline(theta, r, e, t, lw_own, leave_one_out=True)
    return pgpe_gradient(theta, r, e, t, b, lw), pgpe_gradient(theta, r, e, t, b_own, lw_own)


UNBIASED = {
    "PGPE": _plain,
    "PGPE-MB": _moving,
    "PGPE-OB (leave-one-out)": _ob_loo,
    "PGPE-OB per coordinate (leave-one-out)": _ob_per_coordinate_loo,
    "PGPE-OB blockwise (leave-one-out)": _ob_blockwise_loo,
    "PGPE-MB-SyS": _sys_moving,
    "PGPE-OB-SyS (leave-one-out)": _sys_ob_loo,
    "PGPE-OB-SyS per coordinate (leave-one-out)": lambda g: _sys_ob_loo(g, per_coordinate=True),
    "IW-PGPE (rho' wider)": lambda g: _iw(g, "wider"),
    "IW-PGPE (rho' narrower, shifted)": lambda g: _iw(g, "narrower"),
    "IW-PGPE-OB (leave-one-out, rho' wider)": lambda g: _iw_ob_loo(g, "wider"),
    "IW-PGPE-OB (leave-one-out, rho' narrower, shifted)": lambda g: _iw_ob_loo(g, "narrower"),
    "IW-PGPE-OB per coordinate (leave-one-out, rho' wider)": lambda g: _iw_ob_loo(g, "wider", per_coordinate=True),
    # multiple importance weights (the balance heuristic): the "ref" is the same draws weighed by
    # each record's own sampler, so the ratio is Var[mixture] / Var[own sampler]
    "IW-PGPE, mixture of 3 samplers": _iw_mixture,
    "IW-PGPE-OB (leave-one-out), mixture of 3 samplers": lambda g: _iw_mixture(g, leave_one_out=True),
}

def _variance(est: torch.Tensor) -> torch.Tensor:
    """Trace of the covariance (Eq. 3.1) of i.i.d. estimates on dim 0."""
    return est.var(0).sum()


def unbiased_stats(gen, name) -> tuple[float, float | None]:
    """(max |mean − ∇J| / SE over the 2d coordinates, Var[library b] / Var[population b*] or None)."""
    g, ref = UNBIASED[name](gen)
    est = _flat(g)
    ratio = None if ref is None else (_variance(est) / _variance(_flat(ref))).item()
    return _z(est, TRUE_GRAD).max().item(), ratio


# Var[library leave-one-out b] / Var[population b*] (trace over ρ, N = 10): the 20-seed mean + 4 SD
# of the ratio, rounded up (docs/testing.md has mean, SD and max; the SDs are 0.012–0.024). The
# leave-one-out b₋ₙ from 9 samples costs 30–60 % of variance over the population b*; a dropped
# baseline (b = 0) gives ratios of 9 and more. Not asserted for ρ′ narrower than ρ: there
# E[w⁴] is barely finite, and the ratio over 20 seeds ranged from 0.05 to 3.9.
VARIANCE_RATIO_MAX = {
    "PGPE-OB (leave-one-out)": 1.38,
    "PGPE-OB per coordinate (leave-one-out)": 1.52,
    "PGPE-OB blockwise (leave-one-out)": 1.41,
    "PGPE-OB-SyS (leave-one-out)": 1.52,
    "PGPE-OB-SyS per coordinate (leave-one-out)": 1.64,
    "IW-PGPE-OB (leave-one-out, rho' wider)": 1.38,
    "IW-PGPE-OB per coordinate (leave-one-out, rho' wider)": 1.54,
    # Var[mixture weights] / Var[own-sampler weights] on the same draws (the balance heuristic's
    # gain): over 20 seeds mean 0.11, SD 0.07, max 0.23 (0.10, 0.07, 0.22 with the OB); mean + 4 SD
    # rounded up. Each record's own weights (the thesis' §4.2.1) give 1.
    "IW-PGPE, mixture of 3 samplers": 0.5,
    "IW-PGPE-OB (leave-one-out), mixture of 3 samplers": 0.5,
    "REINFORCE-OB (leave-one-out)": 1.59,
    "IW-REINFORCE-OB (leave-one-out)": 1.68,
}


@pytest.mark.parametrize("name", list(UNBIASED))
def test_unbiased_within_4_standard_errors(gen, name):
    z, ratio = unbiased_stats(gen, name)
    assert z < K_SE, f"{name}: max |mean − ∇J| / SE = {z}"
    if name in VARIANCE_RATIO_MAX:  # the library's baseline nearly attains the optimal variance
        assert ratio < VARIANCE_RATIO_MAX[name], f"{name}: Var[library b] / Var[b*] = {ratio}"


def test_the_check_detects_a_biased_estimator(gen):
    """NIW-PGPE (reuse without weights) is inconsistent (§4.2.1): far outside 4 SE."""
    theta, r, e, t, _ = _reused(gen, M, N)
    z = _z(_flat(pgpe_gradient(theta, r, e, t)), TRUE_GRAD)
    assert z.max() > 10 * K_SE, z.tolist()


def test_plug_in_optimal_baseline_bias_is_order_one_over_n(gen):
    """The thesis estimates b* from the same samples (§4.3 says this biases the estimator).
    Measured here: at N = 10 the bias is clearly resolved (> 4 SE); at N = 100 it is at least
    5× smaller (O(1/N) predicts 10×); the leave-one-out variant above has none."""
    biases = {}
    for n, m in ((10, 20_000), (100, 4_000)):
        theta, r, e, t = _draw(gen, m, n)
        est = _flat(pgpe_gradient(theta, r, e, t, pgpe_optimal_baseline(theta, r, e, t)))
        biases[n] = (est.mean(0) - TRUE_GRAD).abs()
        if n == 10:
            assert _z(est, TRUE_GRAD).max() > K_SE
    assert (biases[100].norm() * 5 < biases[10].norm()), {k: v.tolist() for k, v in biases.items()}


def test_plug_in_ob_is_consistent_at_large_n(gen):
    theta, r, e, t = _draw(gen, 2_000, 1_000)
    z = _z(_flat(pgpe_gradient(theta, r, e, t, pgpe_optimal_baseline(theta, r, e, t))), TRUE_GRAD)
    assert (z < K_SE).all(), z.tolist()


def _excess_z(est: dict, b_star: float, e_sq: float, n: int) -> dict[float, float]:
    """|measured − predicted| / SE of Var[b] − Var[b*] = (b − b*)² E[w²‖f‖²] / N (Thm 3.4/4.2 and
    the REINFORCE analogue), on the shared samples, for every b ≠ b* in ``est``; also asserts
    that b* has the smallest variance of all."""
    m = est[b_star].shape[0]
    c_s = est[b_star] - est[b_star].mean(0)
    out = {}
    for b, g in est.items():
        if b == b_star:
            continue
        assert _variance(g) > _variance(est[b_star]), (b, b_star)
        diff = (g - g.mean(0)).square().sum(-1) - c_s.square().sum(-1)
        predicted = excess_variance(b, b_star, e_sq, n)
        out[b] = abs(diff.mean().item() - predicted) / (diff.std().item() / m**0.5)
    return out


def thm_3_4_excess_z(gen) -> dict[float, float]:
    """b* is the library's plug-in (Thm 3.4) from an independent sample of 2·10⁶: with a wrong
    b̂ the excess of b = b̂ ± 2 is off by 2·2·(b̂ − b*)·3B/N (b̂ = 0: thousands of SE)."""
    theta, r, e, t = _draw(gen, 1, 2_000_000)
    b_star = pgpe_optimal_baseline(theta, r, e, t).item()
    m, n = 40_000, 10
    theta, r, e, t = _draw(gen, m, n)
    mean_r = -((ETA - THETA_STAR).square() + TAU.square()).sum().item()
    est = {b: _flat(pgpe_gradient(theta, r, e, t, b)) for b in (b_star, 0.0, mean_r, b_star - 2.0, b_star + 2.0, 0.5 * b_star)}
    return _excess_z(est, b_star, expected_sq_score_norm(TAU).item(), n)  # E‖∇ρ log p‖² = 3B


def test_optimal_baseline_has_the_smallest_variance_and_excess_matches_thm_3_4(gen):
    z = thm_3_4_excess_z(gen)
    assert max(z.values()) < K_SE, z


def thm_4_2_excess_z(gen) -> dict[float, float]:
    """b* is the library's IW plug-in (Thm 4.2) from an independent sample of 4·10⁶ from ρ′
    (w instead of w² moves it by 0.29, which the ±3 excesses see), E[w²‖f‖²] the mean over that
    sample."""
    theta, r, e, t, log_q = _reused(gen, 1, 4_000_000)
    lw = log_importance_weights(theta, e, t, log_q)
    b_star = pgpe_optimal_baseline(theta, r, e, t, lw).item()
    f_eta, f_tau = hyper_score(theta, e, t)
    e_sq = ((2 * lw).exp() * (f_eta.square().sum(-1) + f_tau.square().sum(-1))).mean().item()
    del theta, r, e, t, log_q, lw, f_eta, f_tau

    m, n = 40_000, 10
    theta, r, e, t, log_q = _reused(gen, m, n)
    lw = log_importance_weights(theta, e, t, log_q)
    est = {b: _flat(pgpe_gradient(theta, r, e, t, b, lw)) for b in (b_star, 0.0, b_star + 3.0, b_star - 3.0)}
    return _excess_z(est, b_star, e_sq, n)


def test_iw_optimal_baseline_excess_variance_matches_thm_4_2(gen):
    z = thm_4_2_excess_z(gen)
    assert max(z.values()) < K_SE, z


# --- REINFORCE -------------------------------------------------------------------------


def reinforce_stats(gen, behaviour: bool) -> dict[str, float]:
    """On-policy REINFORCE(-OB) or, with ``behaviour``, IW-REINFORCE(-OB) from the behaviour policy:
    max |z| of the plain and the leave-one-out OB estimator, Var[library b]/Var[population b*],
    and max |z| without the weights (on the behaviour policy's samples)."""
    m, n = 20_000, 10
    mu_s, sigma_s = BEHAVIOUR if behaviour else (MU, SIGMA)
    action, features, returns = _episodes(gen, m, n, mu_s, sigma_s)
    mu, sigma = MU.expand(m, 1, 1), SIGMA.expand(m, 1)
    lw = None
    if behaviour:
        log_q = policy_log_prob(action, features, mu_s.expand(m, 1, 1), sigma_s.expand(m, 1)).sum(-1)
        lw = trajectory_log_weights(action, features, mu, sigma, log_q)
    plain = _rflat(reinforce_gradient(action, features, mu, sigma, returns, log_weights=lw))
    b = reinforce_optimal_baseline(action, features, mu, sigma, returns, lw, leave_one_out=True)
    ob = _rflat(reinforce_gradient(action, features, mu, sigma, returns, b, lw))
    b_pop = (_reinforce_iw_population_baseline() if behaviour else _reinforce_population_baseline(MU.item(), SIGMA.item())).item()
    ref = _rflat(reinforce_gradient(action, features, mu, sigma, returns, b_pop, lw))
    out = {"z_plain": _z(plain, TRUE_POLICY_GRAD).max().item(), "z_ob": _z(ob, TRUE_POLICY_GRAD).max().item(),
           "ratio": (_variance(ob) / _variance(ref)).item()}
    if behaviour:  # without the weights the same samples are far off
        out["z_naive"] = _z(_rflat(reinforce_gradient(action, features, mu, sigma, returns, b)), TRUE_POLICY_GRAD).max().item()
    return out


def test_reinforce_unbiased(gen):
    s = reinforce_stats(gen, behaviour=False)
    assert s["z_plain"] < K_SE and s["z_ob"] < K_SE, s
    assert s["ratio"] < VARIANCE_RATIO_MAX["REINFORCE-OB (leave-one-out)"], s


def test_iw_reinforce_ob_unbiased_with_behaviour_policy(gen):
    s = reinforce_stats(gen, behaviour=True)
    assert s["z_plain"] < K_SE and s["z_ob"] < K_SE, s
    assert s["ratio"] < VARIANCE_RATIO_MAX["IW-REINFORCE-OB (leave-one-out)"], s
    # without the weights: 40.2 ± 0.65 SE off over 20 seeds (min 38.9), so > 37 (mean − 4 SD)
    assert s["z_naive"] > 37, s


def reinforce_excess_z(gen) -> dict[float, float]:
    """§3.3.1 (Greensmith et al.): Var[b] − Var[b*] = (b − b*)² E‖Σₜ ∇ log π‖² / N, with b* the
    library's reinforce_optimal_baseline on an independent sample of 2·10⁶ episodes."""
    a, f, r = _episodes(gen, 1, 2_000_000, MU, SIGMA)
    b_star = reinforce_optimal_baseline(a, f, MU.expand(1, 1, 1), SIGMA.expand(1, 1), r).item()
    e_sq = 3 * T_STEPS / SIGMA.item() ** 2  # E‖Σₜ ∇ log π‖² = (T + 2T)/σ²
    m, n = 40_000, 10
    a, f, r = _episodes(gen, m, n, MU, SIGMA)
    mu, sigma = MU.expand(m, 1, 1), SIGMA.expand(m, 1)
    est = {b: _rflat(reinforce_gradient(a, f, mu, sigma, r, b)) for b in (b_star, 0.0, b_star + 1.0)}
    return _excess_z(est, b_star, e_sq, n)



def test_reinforce_excess_variance_of_a_baseline(gen):
    z = reinforce_excess_z(gen)
    assert max(z.values()) < K_SE, z
