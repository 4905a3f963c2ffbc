"""Importance weights in log space (§4.2) and their faults (RELIABILITY.md)."""

from __future__ import annotations

import math

import pytest
import torch

from pgpe_rl.estimators import (
    effective_sample_size,
    hyper_log_prob,
    iw_pgpe_gradient,
    iw_pgpe_ob_gradient,
    log_importance_weight_range,
    log_importance_weights,
    mixture_log_prob,
    pgpe_gradient,
    pgpe_optimal_baseline,
    self_normalize_log_weights,
    truncate_log_weights,
)

D64 = torch.float64


def _reuse(gen, d=3, n=8, batch=(2,), dtype=D64, shift=0.4, scale=0.9):
    eta_p = torch.randn(*batch, d, generator=gen, dtype=dtype)
    tau_p = 0.5 + torch.rand(*batch, d, generator=gen, dtype=dtype)
    theta = eta_p.unsqueeze(-2) + tau_p.unsqueeze(-2) * torch.randn(*batch, n, d, generator=gen, dtype=dtype)
    log_q = hyper_log_prob(theta, eta_p, tau_p)
    eta, tau = eta_p + shift, tau_p * scale
    returns = torch.randn(*batch, n, generator=gen, dtype=dtype)
    return theta, returns, eta, tau, eta_p, tau_p, log_q


def test_log_weights_are_the_log_density_ratio(gen):
    theta, _, eta, tau, eta_p, tau_p, log_q = _reuse(gen)
    p = torch.distributions.Normal(eta.unsqueeze(-2), tau.unsqueeze(-2)).log_prob(theta).sum(-1)
    q = torch.distributions.Normal(eta_p.unsqueeze(-2), tau_p.unsqueeze(-2)).log_prob(theta).sum(-1)
    torch.testing.assert_close(log_importance_weights(theta, eta, tau, log_q), p - q, rtol=0, atol=1e-12)


def test_iw_pgpe_with_rho_prime_equal_rho_is_pgpe_to_the_bit(gen):
    theta, returns, _, _, eta_p, tau_p, log_q = _reuse(gen, dtype=torch.float32)
    lw = log_importance_weights(theta, eta_p, tau_p, log_q)
    assert torch.equal(lw, torch.zeros_like(lw))
    for b in (0.0, 0.25):
        g_iw = iw_pgpe_gradient(theta, returns, eta_p, tau_p, log_q, b)
        g = pgpe_gradient(theta, returns, eta_p, tau_p, b)
        assert torch.equal(g_iw.eta, g.eta) and torch.equal(g_iw.tau, g.tau)
    g_iw, b_iw = iw_pgpe_ob_gradient(theta, returns, eta_p, tau_p, log_q)
    b = pgpe_optimal_baseline(theta, returns, eta_p, tau_p)
    g = pgpe_gradient(theta, returns, eta_p, tau_p, b)
    assert torch.equal(b_iw, b) and torch.equal(g_iw.eta, g.eta) and torch.equal(g_iw.tau, g.tau)


def test_truncation_with_infinite_cap_is_no_truncation(gen):
    theta, returns, eta, tau, _, _, log_q = _reuse(gen)
    for c in (None, math.inf):
        g_c = iw_pgpe_gradient(theta, returns, eta, tau, log_q, truncation=c)
        g = iw_pgpe_gradient(theta, returns, eta, tau, log_q)
        assert torch.equal(g_c.eta, g.eta) and torch.equal(g_c.tau, g.tau)


def test_truncation_caps_weights_in_log_space(gen):
    lw = torch.tensor([[-3.0, 0.0, 0.5, 900.0]], dtype=D64)  # exp(900) overflows
    t, mask = truncate_log_weights(lw, 2.0)
    assert torch.equal(t, torch.tensor([[-3.0, 0.0, 0.5, math.log(2.0)]], dtype=D64))
    assert mask.tolist() == [[False, False, False, True]]
    with pytest.raises(ValueError, match="truncation c must be > 0"):
        truncate_log_weights(lw, 0.0)


def test_truncated_iw_gradient_matches_min_w_c(gen):
    theta, returns, eta, tau, _, _, log_q = _reuse(gen, shift=0.0, scale=0.5)
    w = log_importance_weights(theta, eta, tau, log_q).exp()
    assert (w > 2).any()
    g = iw_pgpe_gradient(theta, returns, eta, tau, log_q, truncation=2.0)
    ref = pgpe_gradient(theta, returns, eta, tau, log_weights=torch.minimum(w, torch.tensor(2.0, dtype=D64)).log())
    torch.testing.assert_close(g.eta, ref.eta, rtol=0, atol=1e-12)


def test_self_normalized_weights_have_mean_one(gen):
    lw = 50 * torch.randn(3, 7, generator=gen, dtype=D64)
    ln = self_normalize_log_weights(lw)
    torch.testing.assert_close(ln.exp().mean(-1), torch.ones(3, dtype=D64), rtol=1e-12, atol=0)
    torch.testing.assert_close(ln - lw, (ln - lw)[..., :1].expand_as(lw), rtol=0, atol=1e-10)


def test_effective_sample_size_known_cases():
    assert effective_sample_size(torch.zeros(1, 10)).item() == pytest.approx(10.0)
    assert effective_sample_size(torch.tensor([[0.0, -1e4, -1e4]])).item() == pytest.approx(1.0)
    lw = torch.log(torch.tensor([[1.0, 2.0, 3.0]], dtype=D64))
    assert effective_sample_size(lw).item() == pytest.approx(36 / 14)


def test_high_dimensional_float32_weights_stay_finite(gen):
    """d = 10⁴, float32: a density ratio would be 0/0 or inf/inf; log weights are fine."""
    d, n = 10_000, 20
    eta_p = torch.zeros(d)
    tau_p = torch.ones(d)
    theta = eta_p + tau_p * torch.randn(n, d, generator=gen)
    log_q = hyper_log_prob(theta, eta_p, tau_p)
    assert torch.isfinite(log_q).all() and log_q.max() < -1e4  # exp(log q) underflows to 0
    eta, tau = eta_p + 0.2, tau_p * 0.97
    lw = log_importance_weights(theta, eta, tau, log_q)
    assert lw.dtype == torch.float32 and torch.isfinite(lw).all()
    assert lw.abs().max() > 100  # the weights themselves span more than float32 can hold
    ess = effective_sample_size(lw)
    assert torch.isfinite(ess) and 1.0 <= ess.item() <= n
    assert torch.isfinite(self_normalize_log_weights(lw).exp()).all()
    returns = torch.randn(n, generator=gen)
    b = pgpe_optimal_baseline(theta, returns, eta, tau, lw)
    assert torch.isfinite(b)
    g = iw_pgpe_gradient(theta, returns, eta, tau, log_q, baseline=b, self_normalize=True)
    assert torch.isfinite(g.eta).all() and torch.isfinite(g.tau).all()
    g = iw_pgpe_gradient(theta, returns, eta, tau, log_q, baseline=b, truncation=2.0)
    assert torch.isfinite(g.eta).all() and torch.isfinite(g.tau).all()


def test_stale_sample_with_huge_log_weight_is_truncated_without_nan(gen):
    theta, returns, eta, tau, _, _, log_q = _reuse(gen)
    log_q = log_q.clone()
    log_q[0, 3] -= 5000.0  # a stale θ whose recorded density is tiny: log w ≈ +5000
    g = iw_pgpe_gradient(theta, returns, eta, tau, log_q, truncation=2.0)
    assert torch.isfinite(g.eta).all() and torch.isfinite(g.tau).all()
    g_ob, b = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, truncation=2.0)
    assert torch.isfinite(g_ob.eta).all() and torch.isfinite(b).all()


def test_weight_range_matches_a_dense_grid():
    eta, tau = torch.tensor([[0.3, -0.2]], dtype=D64), torch.tensor([[0.5, 1.5]], dtype=D64)
    eta_p, tau_p = torch.tensor([[-0.4, 0.1]], dtype=D64), torch.tensor([[1.0, 1.0]], dtype=D64)
    lo, hi = log_importance_weight_range(eta, tau, eta_p, tau_p)
    assert lo.item() == -math.inf and hi.item() == math.inf  # coordinate 2 has τ > τ′
    # one coordinate at a time against a grid
    grid = torch.linspace(-12, 12, 200_001, dtype=D64)[:, None]
    for i, (kind, expect_hi) in enumerate((("concave", True), ("convex", False))):
        e, t, ep, tp = eta[:, i], tau[:, i], eta_p[:, i], tau_p[:, i]
        lw = torch.distributions.Normal(e, t).log_prob(grid) - torch.distributions.Normal(ep, tp).log_prob(grid)
        lo_i, hi_i = log_importance_weight_range(e[:, None], t[:, None], ep[:, None], tp[:, None])
        if expect_hi:
            assert hi_i.item() == pytest.approx(lw.max().item(), abs=1e-8) and lo_i.item() == -math.inf
        else:
            assert lo_i.item() == pytest.approx(lw.min().item(), abs=1e-8) and hi_i.item() == math.inf
    same = log_importance_weight_range(eta, tau, eta, tau)
    assert same[0].item() == 0.0 and same[1].item() == 0.0


def test_sample_log_prob_shape_and_finiteness_are_checked(gen):
    theta, returns, eta, tau, _, _, log_q = _reuse(gen)
    with pytest.raises(ValueError, match=r"sample_log_prob must have shape \[\*B, N\] = \[2, 8\]"):
        log_importance_weights(theta, eta, tau, log_q[:, :3])
    bad = log_q.clone()
    bad[1, 2] = float("inf")
    with pytest.raises(ValueError, match=r"sample_log_prob contains a non-finite value inf at index \(1, 2\)"):
        log_importance_weights(theta, eta, tau, bad)


def test_the_mixture_of_one_sampler_is_that_sampler(gen):
    theta, _, _, _, eta_p, tau_p, log_q = _reuse(gen)
    s_eta, s_tau = eta_p.unsqueeze(-2).expand_as(theta), tau_p.unsqueeze(-2).expand_as(theta)
    for groups in (None, torch.zeros(theta.shape[-2], dtype=torch.int64)):
        torch.testing.assert_close(mixture_log_prob(theta, s_eta, s_tau, groups), log_q, rtol=0, atol=1e-12)


def test_the_mixture_density_is_the_count_weighted_mean_of_the_samplers(gen):
    """q̄(θ) = Σⱼ (nⱼ/N) p(θ|ρ′ⱼ) for 2 samplers holding 5 and 3 of N = 8 records."""
    theta, _, _, _, eta_p, tau_p, _ = _reuse(gen)
    eta_b, tau_b = eta_p - 0.7, 1.3 * tau_p
    groups = torch.tensor([0, 0, 1, 0, 1, 0, 1, 0])  # any order
    pick = groups.bool()[:, None]
    s_eta = torch.where(pick, eta_b.unsqueeze(-2), eta_p.unsqueeze(-2))
    s_tau = torch.where(pick, tau_b.unsqueeze(-2), tau_p.unsqueeze(-2))
    want = (5 / 8 * hyper_log_prob(theta, eta_p, tau_p).exp() + 3 / 8 * hyper_log_prob(theta, eta_b, tau_b).exp()).log()
    torch.testing.assert_close(mixture_log_prob(theta, s_eta, s_tau, groups), want, rtol=1e-12, atol=0)
    torch.testing.assert_close(mixture_log_prob(theta, s_eta, s_tau), want, rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="sampler_eta differs within a group"):
        mixture_log_prob(theta, s_eta, s_tau, torch.zeros(8, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"groups must have shape \[N\] = \[8\]"):
        mixture_log_prob(theta, s_eta, s_tau, groups[:4])
    with pytest.raises(ValueError, match="sampler_eta and sampler_tau must have theta's shape"):
        mixture_log_prob(theta, eta_p, tau_p)


def test_a_bad_sampler_of_the_mixture_is_named_at_its_record(gen):
    """The error names the records' entry (sampler_eta / sampler_tau) and the record's index in
    its own shape [*B, N, d]; before session 43 it said "eta"/"tau" at an index of a reshape."""
    theta, _, _, _, eta_p, tau_p, _ = _reuse(gen)
    s_eta, s_tau = eta_p.unsqueeze(-2).expand_as(theta).clone(), tau_p.unsqueeze(-2).expand_as(theta).clone()
    bad = s_eta.clone()
    bad[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match=r"^sampler_eta contains a non-finite value nan at index \(1, 2, 0\)"):
        mixture_log_prob(theta, bad, s_tau)
    bad = s_tau.clone()
    bad[1, 4, 2] = 0.0
    with pytest.raises(ValueError, match=r"^sampler_tau must be > 0 everywhere .* at index \(1, 4, 2\) \(shape \(2, 8, "):
        mixture_log_prob(theta, s_eta, bad)


def test_max_ess_window_keeps_the_suffix_of_largest_ess():
    """Per trial the newest K iterations whose weights have the largest Kish ESS (the library's
    effective_sample_size on exactly those records), the smallest such K on a tie; the newest
    iteration is always in; iterations in any order of the records."""
    import math

    from pgpe_rl.estimators import effective_sample_size, max_ess_window

    g = torch.Generator().manual_seed(5)
    its = torch.arange(6).repeat_interleave(4)  # 6 iterations of 4 records, oldest first
    log_w = torch.randn(7, its.numel(), generator=g, dtype=torch.float64) * 1.5
    log_w[0, :4] += 6.0  # one trial whose oldest iteration carries huge weights: dropped
    log_w[1, 19] += 12.0  # one record of the second-newest iteration holds all the weight: K = 1
    log_w[2] = 0.0
    log_w[2, :4] = -math.inf  # equal weights, the oldest iteration weightless: a tie, K = 5
    inside = max_ess_window(log_w, its)
    for b in range(7):
        ess = [float(effective_sample_size(log_w[b, its > 5 - k])) for k in range(1, 7)]
        k = int(inside[b].sum()) // 4
        assert torch.equal(inside[b], its > 5 - k), b  # a suffix of whole iterations
        assert ess[k - 1] == max(ess) and all(e < ess[k - 1] for e in ess[: k - 1]), (b, k, ess)
    assert not bool(inside[0, :4].any())
    assert int(inside[1].sum()) == 4 and int(inside[2].sum()) == 20
    perm = torch.randperm(its.numel(), generator=g)  # the records in another order: the same choice
    assert torch.equal(max_ess_window(log_w[:, perm], its[perm]), inside[:, perm])
    with pytest.raises(ValueError, match="log_weights"):
        max_ess_window(torch.full((2, 24), math.nan, dtype=torch.float64), its)
