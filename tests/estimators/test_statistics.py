"""Monte-Carlo checks of bias and variance on problems with a closed-form gradient.

PGPE problem: R(θ) = −‖θ − θ*‖² + ν, ν ~ N(0, 0.5²), θ ~ N(η, diag τ²), so
J(η, τ) = −‖η − θ*‖² − Σᵢ τᵢ² and ∇η J = −2(η − θ*), ∇τ J = −2τ. Its optimal baseline has the
closed form b* = E[R] − 10d/(3B) (derived in the module docstring of ``_quadratic_b_star``).

REINFORCE problem: T steps with feature φ = 1 and a ~ N(μ, σ²), R = −Σₜ (aₜ − a*)², so
J = −T((μ − a*)² + σ²), ∇μ J = −2T(μ − a*), ∇σ J = −2Tσ.

Each check draws M independent estimates (one per batched trial), each from N samples, and
compares the Monte-Carlo mean with the truth in units of its standard error. Seeds are fixed;
the thresholds are stated where they are used.
"""

from __future__ import annotations

import pytest
import torch

from pgpe_rl.estimators import (
    excess_variance,
    expected_sq_score_norm,
    hyper_log_prob,
    hyper_score,
    log_importance_weights,
    moving_average_baseline,
    pgpe_gradient,
    pgpe_optimal_baseline,
    pgpe_optimal_baseline_per_coordinate,
    policy_log_prob,
    reinforce_gradient,
    reinforce_optimal_baseline,
    symmetric_optimal_baseline,
    symmetric_pgpe_gradient,
    trajectory_log_weights,
    trajectory_scores,
)

D64 = torch.float64
K_SE = 4.0  # "within 4 standard errors"
THETA_STAR = torch.tensor([0.7, -0.3, 1.0], dtype=D64)
ETA = torch.tensor([0.0, 0.4, -0.5], dtype=D64)
TAU = torch.tensor([1.0, 0.5, 2.0], dtype=D64)
TRUE_GRAD = torch.cat([-2 * (ETA - THETA_STAR), -2 * TAU])


def _returns(theta: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    noise = 0.5 * torch.randn(theta.shape[:-1], generator=gen, dtype=D64)
    return -(theta - THETA_STAR).square().sum(-1) + noise


def _quadratic_b_star(eta: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """b* = E[R ‖f‖²]/E[‖f‖²] for the quadratic problem.

    With θ = η + τz, δ = η − θ*: ‖f‖² = Σᵢ (zᵢ⁴ − zᵢ² + 1)/τᵢ² (E = 3B), and
    E[(δⱼ + τⱼzⱼ)² (zᵢ⁴ − zᵢ² + 1)] = 3(δⱼ² + τⱼ²) for j ≠ i, 3δᵢ² + 13τᵢ² for j = i, so
    E[R‖f‖²] = −(3 S B + 10 d) with S = Σ(δ² + τ²) = −E[R], hence b* = −S − 10d/(3B).
    """
    s = ((eta - THETA_STAR).square() + tau.square()).sum()
    return -s - 10 * eta.numel() / (3 * tau.pow(-2).sum())


def _draw(gen, m, n, eta=ETA, tau=TAU):
    theta = eta + tau * torch.randn(m, n, eta.numel(), generator=gen, dtype=D64)
    return theta, _returns(theta, gen), eta.expand(m, -1), tau.expand(m, -1)


def _z(estimates: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    se = estimates.std(0) / estimates.shape[0] ** 0.5
    return (estimates.mean(0) - truth).abs() / se


def _flat(g) -> torch.Tensor:
    return torch.cat([g[0], g[1]], -1)


M, N = 20_000, 10


def _plain(gen):
    theta, r, e, t = _draw(gen, M, N)
    return pgpe_gradient(theta, r, e, t)


def _moving(gen):
    # the state carried from "earlier iterations": a fixed constant, independent of this batch
    theta, r, e, t = _draw(gen, M, N)
    b, _ = moving_average_baseline(r, torch.full((M,), -4.0, dtype=D64), xi=0.1)
    return pgpe_gradient(theta, r, e, t, b)


def _ob_loo(gen):
    theta, r, e, t = _draw(gen, M, N)
    return pgpe_gradient(theta, r, e, t, pgpe_optimal_baseline(theta, r, e, t, leave_one_out=True))


def _ob_per_coordinate_loo(gen):
    theta, r, e, t = _draw(gen, M, N)
    return pgpe_gradient(theta, r, e, t, pgpe_optimal_baseline_per_coordinate(theta, r, e, t, leave_one_out=True))


def _symmetric_draw(gen, m, p):
    eps = TAU * torch.randn(m, p, 3, generator=gen, dtype=D64)
    theta = torch.cat([ETA + eps, ETA - eps], -2)
    return theta, _returns(theta, gen), ETA.expand(m, -1), TAU.expand(m, -1)


def _sys_moving(gen):
    theta, r, e, t = _symmetric_draw(gen, M, N // 2)
    p = N // 2
    b, _ = moving_average_baseline(0.5 * (r[:, :p] + r[:, p:]), torch.full((M,), -4.0, dtype=D64), xi=0.1)
    return symmetric_pgpe_gradient(theta, r, e, t, b)


def _sys_ob_loo(gen):
    theta, r, e, t = _symmetric_draw(gen, M, N // 2)
    return symmetric_pgpe_gradient(theta, r, e, t, symmetric_optimal_baseline(theta, r, e, t, leave_one_out=True))


# Two sampling distributions ρ′ ≠ ρ: one wider than ρ (the usual reuse case, weights bounded
# above), one narrower and shifted (chosen so that swapped weights q/p would be caught: with
# them the mean is > 100 SE off, while with p/q it is within 4).
REUSE = {
    "wider": (torch.tensor([0.3, 0.0, -0.2], dtype=D64), torch.tensor([1.2, 0.7, 2.2], dtype=D64)),
    "narrower": (ETA + 0.5, 0.9 * TAU),
}


def _reused(gen, m=M, n=N, which="wider"):
    """Samples from ρ′ ≠ ρ with their recorded log-densities."""
    eta_p, tau_p = REUSE[which]
    theta = eta_p + tau_p * torch.randn(m, n, 3, generator=gen, dtype=D64)
    log_q = hyper_log_prob(theta, eta_p.expand(m, -1), tau_p.expand(m, -1))
    return theta, _returns(theta, gen), ETA.expand(m, -1), TAU.expand(m, -1), log_q


def _iw(gen, which):
    theta, r, e, t, log_q = _reused(gen, which=which)
    return pgpe_gradient(theta, r, e, t, log_weights=log_importance_weights(theta, e, t, log_q))


def _iw_ob_loo(gen, which):
    theta, r, e, t, log_q = _reused(gen, which=which)
    lw = log_importance_weights(theta, e, t, log_q)
    return pgpe_gradient(theta, r, e, t, pgpe_optimal_baseline(theta, r, e, t, lw, leave_one_out=True), lw)


UNBIASED = {
    "PGPE": _plain,
    "PGPE-MB": _moving,
    "PGPE-OB (leave-one-out)": _ob_loo,
    "PGPE-OB per coordinate (leave-one-out)": _ob_per_coordinate_loo,
    "PGPE-MB-SyS": _sys_moving,
    "PGPE-OB-SyS (leave-one-out)": _sys_ob_loo,
    "IW-PGPE (rho' wider)": lambda g: _iw(g, "wider"),
    "IW-PGPE (rho' narrower, shifted)": lambda g: _iw(g, "narrower"),
    "IW-PGPE-OB (leave-one-out, rho' wider)": lambda g: _iw_ob_loo(g, "wider"),
    "IW-PGPE-OB (leave-one-out, rho' narrower, shifted)": lambda g: _iw_ob_loo(g, "narrower"),
}


@pytest.mark.parametrize("name", list(UNBIASED))
def test_unbiased_within_4_standard_errors(gen, name):
    est = _flat(UNBIASED[name](gen))
    z = _z(est, TRUE_GRAD)
    assert (z < K_SE).all(), f"{name}: |mean − ∇J| / SE = {z.tolist()}"


def test_the_check_detects_a_biased_estimator(gen):
    """NIW-PGPE (reuse without weights) is inconsistent (§4.2.1): far outside 4 SE."""
    theta, r, e, t, _ = _reused(gen)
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


def _variance(est: torch.Tensor) -> torch.Tensor:
    """Trace of the covariance (Eq. 3.1) of i.i.d. estimates on dim 0."""
    return est.var(0).sum()


def test_optimal_baseline_has_the_smallest_variance_and_excess_matches_thm_3_4(gen):
    m, n = 40_000, 10
    theta, r, e, t = _draw(gen, m, n)
    b_star = _quadratic_b_star(ETA, TAU).item()
    mean_r = -((ETA - THETA_STAR).square() + TAU.square()).sum().item()
    est = {b: _flat(pgpe_gradient(theta, r, e, t, b)) for b in (b_star, 0.0, mean_r, b_star - 2.0, b_star + 2.0, 0.5 * b_star)}
    v_star = _variance(est[b_star])
    e_sq = expected_sq_score_norm(TAU).item()  # E‖∇ρ log p‖² = 3B
    for b, g in est.items():
        if b == b_star:
            continue
        assert _variance(g) > v_star, b
        # Thm 3.4: Var[b] − Var[b*] = (b − b*)² E‖f‖² / N, checked on the shared samples
        c_b, c_s = g - g.mean(0), est[b_star] - est[b_star].mean(0)
        diff = c_b.square().sum(-1) - c_s.square().sum(-1)
        predicted = excess_variance(b, b_star, e_sq, n)
        z = abs(diff.mean().item() - predicted) / (diff.std().item() / m**0.5)
        assert z < K_SE, (b, diff.mean().item(), predicted, z)


def test_iw_optimal_baseline_excess_variance_matches_thm_4_2(gen):
    # population b* and E[w²‖f‖²] under ρ′, from an independent large sample
    theta, r, e, t, log_q = _reused(gen, m=1, n=4_000_000)
    w2 = 2 * log_importance_weights(theta, e, t, log_q)
    f_eta, f_tau = hyper_score(theta, e, t)
    q = w2.exp() * (f_eta.square().sum(-1) + f_tau.square().sum(-1))
    b_star = ((q * r).sum() / q.sum()).item()
    e_sq = q.mean().item()

    m, n = 40_000, 10
    theta, r, e, t, log_q = _reused(gen, m, n)
    lw = log_importance_weights(theta, e, t, log_q)
    est = {b: _flat(pgpe_gradient(theta, r, e, t, b, lw)) for b in (b_star, 0.0, b_star + 3.0, b_star - 3.0)}
    c_s = est[b_star] - est[b_star].mean(0)
    for b, g in est.items():
        if b == b_star:
            continue
        assert _variance(g) > _variance(est[b_star]), b
        diff = (g - g.mean(0)).square().sum(-1) - c_s.square().sum(-1)
        predicted = excess_variance(b, b_star, e_sq, n)
        z = abs(diff.mean().item() - predicted) / (diff.std().item() / m**0.5)
        assert z < K_SE, (b, diff.mean().item(), predicted, z)


# --- REINFORCE -------------------------------------------------------------------------
T_STEPS, A_STAR = 5, 0.8
MU, SIGMA = torch.tensor([[0.2]], dtype=D64), torch.tensor([0.6], dtype=D64)
TRUE_POLICY_GRAD = torch.tensor([-2 * T_STEPS * (0.2 - A_STAR), -2 * T_STEPS * 0.6], dtype=D64)


def _episodes(gen, m, n, mu, sigma):
    features = torch.ones(m, n, T_STEPS, 1, dtype=D64)
    action = mu[0, 0] + sigma[0] * torch.randn(m, n, T_STEPS, 1, generator=gen, dtype=D64)
    returns = -(action[..., 0] - A_STAR).square().sum(-1)
    return action, features, returns


def _rflat(g) -> torch.Tensor:
    return torch.cat([g.mu.flatten(-2), g.sigma], -1)


def test_reinforce_unbiased(gen):
    m, n = 20_000, 10
    action, features, returns = _episodes(gen, m, n, MU, SIGMA)
    mu, sigma = MU.expand(m, 1, 1), SIGMA.expand(m, 1)
    plain = _rflat(reinforce_gradient(action, features, mu, sigma, returns))
    assert (_z(plain, TRUE_POLICY_GRAD) < K_SE).all()
    b = reinforce_optimal_baseline(action, features, mu, sigma, returns, leave_one_out=True)
    ob = _rflat(reinforce_gradient(action, features, mu, sigma, returns, b))
    assert (_z(ob, TRUE_POLICY_GRAD) < K_SE).all()
    assert _variance(ob) < _variance(plain)


def test_iw_reinforce_ob_unbiased_with_behaviour_policy(gen):
    m, n = 20_000, 10
    mu_p, sigma_p = torch.tensor([[0.35]], dtype=D64), torch.tensor([0.7], dtype=D64)
    action, features, returns = _episodes(gen, m, n, mu_p, sigma_p)
    log_q = policy_log_prob(action, features, mu_p.expand(m, 1, 1), sigma_p.expand(m, 1)).sum(-1)
    mu, sigma = MU.expand(m, 1, 1), SIGMA.expand(m, 1)
    lw = trajectory_log_weights(action, features, mu, sigma, log_q)
    b = reinforce_optimal_baseline(action, features, mu, sigma, returns, lw, leave_one_out=True)
    est = _rflat(reinforce_gradient(action, features, mu, sigma, returns, b, lw))
    z = _z(est, TRUE_POLICY_GRAD)
    assert (z < K_SE).all(), z.tolist()
    # without the weights the same samples are far off
    naive = _rflat(reinforce_gradient(action, features, mu, sigma, returns, b))
    assert _z(naive, TRUE_POLICY_GRAD).max() > 10 * K_SE


def test_reinforce_excess_variance_of_a_baseline(gen):
    """§3.3.1 (Greensmith et al.): Var[b] − Var[b*] = (b − b*)² E‖Σₜ ∇ log π‖² / N."""
    a, f, r = _episodes(gen, 1, 2_000_000, MU, SIGMA)
    s_mu, s_sigma = trajectory_scores(a, f, MU.expand(1, 1, 1), SIGMA.expand(1, 1))
    q = s_mu.square().sum((-1, -2)) + s_sigma.square().sum(-1)
    b_star, e_sq = ((q * r).sum() / q.sum()).item(), q.mean().item()
    m, n = 40_000, 10
    a, f, r = _episodes(gen, m, n, MU, SIGMA)
    mu, sigma = MU.expand(m, 1, 1), SIGMA.expand(m, 1)
    est = {b: _rflat(reinforce_gradient(a, f, mu, sigma, r, b)) for b in (b_star, 0.0, b_star + 1.0)}
    c_s = est[b_star] - est[b_star].mean(0)
    for b in (0.0, b_star + 1.0):
        g = est[b]
        diff = (g - g.mean(0)).square().sum(-1) - c_s.square().sum(-1)
        predicted = excess_variance(b, b_star, e_sq, n)
        z = abs(diff.mean().item() - predicted) / (diff.std().item() / m**0.5)
        assert z < K_SE, (b, diff.mean().item(), predicted, z)
