"""eNAC (§2.3.2, Peters & Schaal 2008) and TIW-eNAC (§4.3.2): the regression against a naive
implementation, and the natural gradient against F⁻¹∇J in closed form on a Gaussian bandit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pgpe_rl.estimators import (
    enac_gradient,
    enac_regression,
    flat_trajectory_scores,
    policy_log_prob,
    reinforce_gradient,
    statistics_enac_gradient,
    trajectory_log_weights,
    truncate_log_weights,
)
from pgpe_rl.estimators.reinforce import trajectory_statistics

from ..conftest import standard_error_check

D64 = torch.float64


def _problem(gen, batch=(3,), n=24, t=5, ell=3, k=2, off_policy=True):
    mu = torch.randn(*batch, ell, k, generator=gen, dtype=D64)
    sigma = 0.5 + torch.rand(*batch, k, generator=gen, dtype=D64)
    mu_b = mu + (0.3 * torch.randn(mu.shape, generator=gen, dtype=D64) if off_policy else 0.0)
    sigma_b = sigma * (1.3 if off_policy else 1.0)
    f = torch.randn(*batch, n, t, ell, generator=gen, dtype=D64)
    a = f @ mu_b.unsqueeze(-3) + sigma_b[..., None, None, :] * torch.randn(*batch, n, t, k, generator=gen, dtype=D64)
    r = -(a - 0.5).square().sum((-1, -2)) + torch.randn(*batch, n, generator=gen, dtype=D64)
    log_q = policy_log_prob(a, f, mu_b, sigma_b).sum(-1)
    return a, f, mu, sigma, r, log_q


def _naive_enac(a, f, mu, sigma, r, w, lengths=None):
    """Per trial: ψₙ by autograd of Σ_{t<Lₙ} log N(aₜ; Mᵀφₜ, σ²) one episode at a time (Lₙ = T
    without ``lengths``), then the w-weighted least squares of R on [ψ, 1] by numpy's lstsq
    (minimum norm)."""
    batch, n = r.shape
    ell, k = mu.shape[-2:]
    gs, js = [], []
    for b in range(batch):
        rows = []
        for i in range(n):
            m = mu[b].clone().requires_grad_(True)
            s = sigma[b].clone().requires_grad_(True)
            end = a.shape[-2] if lengths is None else int(lengths[b, i])
            dist = torch.distributions.Normal(f[b, i, :end] @ m, s)
            dist.log_prob(a[b, i, :end]).sum().backward()
            rows.append(torch.cat([m.grad.reshape(-1), s.grad]).numpy())
        x = np.concatenate([np.stack(rows), np.ones((n, 1))], 1)
        sw = np.sqrt(w[b].numpy())[:, None]
        sol = np.linalg.lstsq(sw * x, sw[:, 0] * r[b].numpy(), rcond=None)[0]
        gs.append(sol[:-1])
        js.append(sol[-1])
    g = torch.tensor(np.stack(gs))
    return g[:, : ell * k].reshape(batch, ell, k), g[:, ell * k :], torch.tensor(js)


@pytest.mark.parametrize("weighted", [False, True])
def test_matches_naive_weighted_least_squares(gen, weighted):
    a, f, mu, sigma, r, log_q = _problem(gen)
    lw = None
    w = torch.ones_like(r)
    if weighted:  # TIW-eNAC: truncated trajectory weights
        lw, truncated = truncate_log_weights(trajectory_log_weights(a, f, mu, sigma, log_q), 2.0)
        assert truncated.any() and not truncated.all()
        w = lw.exp()
    g_mu, g_sigma, j = _naive_enac(a, f, mu, sigma, r, w)
    g, b = enac_gradient(a, f, mu, sigma, r, lw, ridge=0.0)
    torch.testing.assert_close(g.mu, g_mu, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(g.sigma, g_sigma, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(b, j, rtol=1e-9, atol=1e-9)
    # the default ridge (λ = 1e-6 relative) moves a well-posed solution by O(λ) only
    g2, b2 = enac_gradient(a, f, mu, sigma, r, lw)
    want = torch.cat([g_mu.flatten(-2), g_sigma], -1)
    got = torch.cat([g2.mu.flatten(-2), g2.sigma], -1)
    assert ((got - want).norm(dim=-1) / want.norm(dim=-1)).max() < 1e-4
    torch.testing.assert_close(b2, j, rtol=1e-4, atol=1e-5)


def _early_ending(gen, batch=(3,), n=30, t=8, ell=3, k=2):
    """Episodes of behaviour policies near (M, σ) that end after Lₙ ∈ [1, T] steps, their steps
    after the end zero (as :func:`pgpe_rl.collectors.gaussian_episode_batch` pads them), and
    Σ_{t<Lₙ} log π′ by torch's Normal over the steps taken."""
    mu = torch.randn(*batch, ell, k, generator=gen, dtype=D64)
    sigma = 0.5 + torch.rand(*batch, k, generator=gen, dtype=D64)
    mu_b = mu + 0.3 * torch.randn(mu.shape, generator=gen, dtype=D64)
    sigma_b = 1.3 * sigma
    lengths = torch.randint(1, t + 1, (*batch, n), generator=gen)
    lengths[..., 0] = t
    taken = (torch.arange(t) < lengths[..., None]).to(D64)  # [*B, N, T]
    f = torch.randn(*batch, n, t, ell, generator=gen, dtype=D64) * taken[..., None]
    a = (f @ mu_b.unsqueeze(-3) + sigma_b[..., None, None, :] * torch.randn(*batch, n, t, k, generator=gen, dtype=D64))
    a = a * taken[..., None]
    dist = torch.distributions.Normal(f @ mu_b.unsqueeze(-3), sigma_b[..., None, None, :])
    log_q = (dist.log_prob(a).sum(-1) * taken).sum(-1)
    r = -(a - 0.5).square().sum((-1, -2)) + torch.randn(*batch, n, generator=gen, dtype=D64)
    return a, f, mu, sigma, r, log_q, lengths, taken


def test_early_ending_episodes_regress_the_scores_of_the_steps_taken(gen):
    """TIW-eNAC on episodes that end early (``env=gym``): from the statistics of the steps taken and
    Lₙ, g and J equal the naive weighted regression on ψₙ = ∇θ Σ_{t<Lₙ} log π by autograd, each
    weighted by min{Π_{t<Lₙ} π/π′, 2} from torch's Normal. (A padded step counted as taken adds
    −1/σ to ψ's σ part; a length of T for every episode fails this test.)"""
    a, f, mu, sigma, r, log_q, lengths, taken = _early_ending(gen)
    dist = torch.distributions.Normal(f @ mu.unsqueeze(-3), sigma[..., None, None, :])
    want_lw = ((dist.log_prob(a).sum(-1) * taken).sum(-1) - log_q).clamp(max=np.log(2.0))
    stats = trajectory_statistics(a, f)
    g, j, lw, truncated = statistics_enac_gradient(stats, lengths, mu, sigma, r, log_q, truncation=2.0, ridge=0.0)
    assert truncated.any() and not truncated.all()
    torch.testing.assert_close(lw, want_lw, rtol=0, atol=1e-9)
    g_mu, g_sigma, want_j = _naive_enac(a, f, mu, sigma, r, want_lw.exp(), lengths)
    torch.testing.assert_close(g.mu, g_mu, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(g.sigma, g_sigma, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(j, want_j, rtol=1e-8, atol=1e-8)
    # without weights: eNAC, w ≡ 1
    g0, j0, lw0, t0 = statistics_enac_gradient(stats, lengths, mu, sigma, r, ridge=0.0)
    assert lw0 is None and t0 is None
    g_mu0, g_sigma0, want_j0 = _naive_enac(a, f, mu, sigma, r, torch.ones_like(r), lengths)
    torch.testing.assert_close(g0.mu, g_mu0, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(g0.sigma, g_sigma0, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(j0, want_j0, rtol=1e-8, atol=1e-8)


def test_the_statistics_form_at_a_fixed_length_is_the_trajectory_form(gen):
    """Every Lₙ = T (an int or a tensor of T): the statistics form gives enac_gradient's g and J
    with TIW-eNAC's truncated trajectory weights, to rounding."""
    a, f, mu, sigma, r, log_q = _problem(gen)
    lw, _ = truncate_log_weights(trajectory_log_weights(a, f, mu, sigma, log_q), 2.0)
    want, want_j = enac_gradient(a, f, mu, sigma, r, lw)
    stats = trajectory_statistics(a, f)
    t = a.shape[-2]
    for steps in (t, torch.full(r.shape, t)):
        g, j, got_lw, _ = statistics_enac_gradient(stats, steps, mu, sigma, r, log_q, truncation=2.0)
        torch.testing.assert_close(got_lw, lw, rtol=0, atol=1e-10)
        torch.testing.assert_close(g.mu, want.mu, rtol=1e-8, atol=1e-10)
        torch.testing.assert_close(g.sigma, want.sigma, rtol=1e-8, atol=1e-10)
        torch.testing.assert_close(j, want_j, rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="returns"):
        statistics_enac_gradient(stats, t, mu, sigma, r[..., :-1])
    with pytest.raises(ValueError, match="steps"):
        statistics_enac_gradient(stats, torch.zeros(r.shape, dtype=torch.long), mu, sigma, r)


def test_weights_are_relative(gen):
    a, f, mu, sigma, r, log_q = _problem(gen)
    lw = trajectory_log_weights(a, f, mu, sigma, log_q)
    g1, b1 = enac_gradient(a, f, mu, sigma, r, lw)
    g2, b2 = enac_gradient(a, f, mu, sigma, r, lw + 300.0)  # exp would overflow; softmax does not
    torch.testing.assert_close(g1.mu, g2.mu, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(b1, b2, rtol=1e-10, atol=1e-12)


def test_underdetermined_system_gives_the_minimum_norm_solution(gen):
    """N = 6 records for p + 1 = 9 unknowns: the ridge gives pinv's minimum-norm g."""
    a, f, mu, sigma, r, _ = _problem(gen, n=6, ell=3, k=2)
    psi = flat_trajectory_scores(a, f, mu, sigma)
    g, _ = enac_regression(psi, r, ridge=1e-10)
    dpsi = (psi - psi.mean(-2, keepdim=True)).numpy()
    dr = (r - r.mean(-1, keepdim=True)).numpy()
    want = torch.tensor(np.stack([np.linalg.lstsq(dpsi[b], dr[b], rcond=None)[0] for b in range(3)]))
    assert ((g - want).norm(dim=-1) / want.norm(dim=-1)).max() < 1e-5
    # and the fit interpolates the returns exactly (N ≤ p)
    _, j = enac_regression(psi, r, ridge=1e-10)
    torch.testing.assert_close((psi * g[:, None]).sum(-1) + j[:, None], r, rtol=1e-6, atol=1e-6)


def test_exact_when_returns_are_linear_in_the_scores(gen):
    """At μ = w*, R = −(a − w*ᵀφ)² = −σ²z² = −σ³ ψ_σ − σ²: the regression has no residual,
    so any N > p + 1 recovers g = (0, −σ³), J = −σ² exactly."""
    ell, n = 2, 10
    mu = torch.tensor([[[0.3], [-0.7]]], dtype=D64)
    sigma = torch.tensor([[0.6]], dtype=D64)
    f = torch.randn(1, n, 1, ell, generator=gen, dtype=D64)
    a = f @ mu.unsqueeze(-3) + 0.6 * torch.randn(1, n, 1, 1, generator=gen, dtype=D64)
    r = -(a - f @ mu.unsqueeze(-3)).square().sum((-1, -2))
    g, j = enac_gradient(a, f, mu, sigma, r, ridge=0.0)
    torch.testing.assert_close(g.mu, torch.zeros_like(mu), rtol=0, atol=1e-12)
    torch.testing.assert_close(g.sigma, -(sigma**3), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(j, -(sigma[:, 0] ** 2), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("off_policy", [False, True])
def test_natural_gradient_is_inverse_fisher_times_gradient(gen, off_policy):
    """One-step Gaussian bandit: φ ~ N(0, diag(1, 4)), a ~ N(μᵀφ, σ²), R = −(a − w*ᵀφ)².
    F = diag(E[φφᵀ]/σ², 2/σ²) and ∇J = (−2 E[φφᵀ](μ − w*), −2σ), so F⁻¹∇J = (−2σ²(μ − w*), −σ³),
    whatever the feature covariance. The eNAC direction averaged over M independent batches
    matches it within 4 SE (on-policy, and from a behaviour policy with untruncated weights);
    the vanilla gradient (Eq. 2.2) does not point the same way.

    eNAC is a least-squares (ratio) estimator: consistent, with an O(1/N) bias (at N = 60 it
    shrinks g by ~10 % here, 8–13 SE with 3000 trials), hence few long batches: N = 1000, and
    N = 2000 with weights (the self-normalised weighting adds its own O(1/N))."""
    m_trials, n, ell = (100, 2000, 2) if off_policy else (200, 1000, 2)
    mu = torch.tensor([[0.4], [-0.2]], dtype=D64).expand(m_trials, ell, 1)
    w_star = torch.tensor([[-0.5], [0.3]], dtype=D64)
    sigma = torch.full((m_trials, 1), 0.5, dtype=D64)
    scale = torch.tensor([1.0, 2.0], dtype=D64)
    f = (scale * torch.randn(m_trials, n, 1, ell, generator=gen, dtype=D64))
    mu_b, sigma_b = (mu + 0.2, sigma * 1.4) if off_policy else (mu, sigma)
    a = f @ mu_b.unsqueeze(-3) + sigma_b[..., None, None, :] * torch.randn(m_trials, n, 1, 1, generator=gen, dtype=D64)
    r = -(a - f @ w_star).square().sum((-1, -2))
    lw = trajectory_log_weights(a, f, mu, sigma, policy_log_prob(a, f, mu_b, sigma_b).sum(-1)) if off_policy else None
    g, _ = enac_gradient(a, f, mu, sigma, r, lw)
    est = torch.cat([g.mu.flatten(-2), g.sigma], -1)  # [M, 3]
    truth = torch.cat([(-2 * 0.25 * (mu[0] - w_star)).flatten(), torch.tensor([-(0.5**3)], dtype=D64)])
    z, se = standard_error_check(est, truth)
    assert (z < 4.0).all(), (est.mean(0), truth, se)
    assert (se < 0.05 * truth.abs()).all()  # the test has the power to see a wrong direction
    vanilla = reinforce_gradient(a, f, mu, sigma, r, 0.0, lw)
    v = torch.cat([vanilla.mu.flatten(-2), vanilla.sigma], -1).mean(0)
    cos = torch.dot(v, truth) / (v.norm() * truth.norm())
    assert cos < 0.95, cos


def test_equal_returns_and_single_records_give_exactly_zero(gen):
    a, f, mu, sigma, r, log_q = _problem(gen)
    flat = torch.full_like(r, -17.43)
    g, b = enac_gradient(a, f, mu, sigma, flat, trajectory_log_weights(a, f, mu, sigma, log_q))
    assert torch.equal(g.mu, torch.zeros_like(g.mu)) and torch.equal(g.sigma, torch.zeros_like(g.sigma))
    torch.testing.assert_close(b, torch.full_like(b, -17.43), rtol=0, atol=1e-12)
    g1, b1 = enac_gradient(a[:, :1], f[:, :1], mu, sigma, r[:, :1])  # N = 1: C = 0
    assert torch.equal(g1.mu, torch.zeros_like(g1.mu)) and torch.equal(b1, r[:, 0])


def test_no_trial_dims_and_excluded_records(gen):
    a, f, mu, sigma, r, log_q = _problem(gen, batch=())
    lw = trajectory_log_weights(a, f, mu, sigma, log_q)
    g, b = enac_gradient(a, f, mu, sigma, r, lw)
    assert g.mu.shape == mu.shape and g.sigma.shape == sigma.shape and b.shape == ()
    # a record with weight 0 (log w = −inf) is the same as leaving it out
    lw2 = lw.clone()
    lw2[3] = -torch.inf
    keep = torch.arange(r.shape[-1]) != 3
    g2, b2 = enac_gradient(a, f, mu, sigma, r, lw2)
    g3, b3 = enac_gradient(a[keep], f[keep], mu, sigma, r[keep], lw[keep])
    torch.testing.assert_close(g2.mu, g3.mu, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(b2, b3, rtol=1e-10, atol=1e-12)


def test_errors(gen):
    a, f, mu, sigma, r, log_q = _problem(gen)
    lw = trajectory_log_weights(a, f, mu, sigma, log_q)
    bad = lw.clone()
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"log_weights contains nan at index \(1, 2\)"):
        enac_gradient(a, f, mu, sigma, r, bad)
    with pytest.raises(ValueError, match="ridge must be ≥ 0"):
        enac_gradient(a, f, mu, sigma, r, ridge=-1.0)
    with pytest.raises(ValueError, match=r"returns must have shape \[\*B, N\]"):
        enac_gradient(a, f, mu, sigma, r[:, :3])
