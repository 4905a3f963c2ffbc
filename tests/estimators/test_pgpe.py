"""PGPE estimators (Eq. 2.4, §3.3, §3.4.1) against naive per-sample loops of the equations."""

from __future__ import annotations

import pytest
import torch

from pgpe_rl.estimators import (
    pgpe_gradient,
    pgpe_optimal_baseline,
    pgpe_optimal_baseline_blockwise,
    pgpe_optimal_baseline_per_coordinate,
    symmetric_optimal_baseline,
    symmetric_pgpe_gradient,
)

D64 = torch.float64


def _problem(gen, batch=(3,), n=6, d=4):
    eta = torch.randn(*batch, d, generator=gen, dtype=D64)
    tau = 0.3 + torch.rand(*batch, d, generator=gen, dtype=D64)
    theta = eta.unsqueeze(-2) + tau.unsqueeze(-2) * torch.randn(*batch, n, d, generator=gen, dtype=D64)
    returns = torch.randn(*batch, n, generator=gen, dtype=D64)
    return theta, returns, eta, tau


def _naive_gradient(theta, returns, eta, tau, b_eta, b_tau, w=None):
    """Eq. 2.4 with baseline and weights, one sample and one coordinate at a time."""
    m_, n, d = theta.shape
    g_eta = torch.zeros(m_, d, dtype=D64)
    g_tau = torch.zeros(m_, d, dtype=D64)
    for m in range(m_):
        for k in range(n):
            wk = 1.0 if w is None else w[m, k]
            for i in range(d):
                diff = theta[m, k, i] - eta[m, i]
                g_eta[m, i] += wk * (returns[m, k] - b_eta(m, k, i)) * diff / tau[m, i] ** 2 / n
                g_tau[m, i] += wk * (returns[m, k] - b_tau(m, k, i)) * (diff**2 - tau[m, i] ** 2) / tau[m, i] ** 3 / n
    return g_eta, g_tau


def _naive_ob(theta, returns, eta, tau, w=None, block=None):
    """b* = Σ R w² ‖f‖² / Σ w² ‖f‖² (Thm 3.4 / 4.2) with explicit loops."""
    m_, n, d = theta.shape
    out = torch.zeros(m_, dtype=D64)
    for m in range(m_):
        num = den = 0.0
        for k in range(n):
            q = 0.0
            for i in range(d):
                diff = theta[m, k, i] - eta[m, i]
                if block in (None, "eta"):
                    q += (diff / tau[m, i] ** 2) ** 2
                if block in (None, "tau"):
                    q += ((diff**2 - tau[m, i] ** 2) / tau[m, i] ** 3) ** 2
            wk = 1.0 if w is None else w[m, k]
            num += returns[m, k] * wk**2 * q
            den += wk**2 * q
        out[m] = num / den
    return out


@pytest.mark.parametrize("weighted", [False, True])
def test_pgpe_gradient_matches_naive_loop(gen, weighted):
    theta, returns, eta, tau = _problem(gen)
    lw = torch.randn(returns.shape, generator=gen, dtype=D64) if weighted else None
    w = None if lw is None else lw.exp()
    for b in (0.0, 0.7):
        g = pgpe_gradient(theta, returns, eta, tau, b, lw)
        ref = _naive_gradient(theta, returns, eta, tau, lambda m, k, i: b, lambda m, k, i: b, w)
        torch.testing.assert_close(g.eta, ref[0], rtol=0, atol=1e-12)
        torch.testing.assert_close(g.tau, ref[1], rtol=0, atol=1e-12)
    b_s = torch.randn(returns.shape, generator=gen, dtype=D64)  # per-sample (moving average)
    g = pgpe_gradient(theta, returns, eta, tau, b_s, lw)
    ref = _naive_gradient(theta, returns, eta, tau, lambda m, k, i: b_s[m, k], lambda m, k, i: b_s[m, k], w)
    torch.testing.assert_close(g.eta, ref[0], rtol=0, atol=1e-12)


def test_optimal_baselines_match_naive_loops(gen):
    theta, returns, eta, tau = _problem(gen)
    lw = torch.randn(returns.shape, generator=gen, dtype=D64)
    torch.testing.assert_close(pgpe_optimal_baseline(theta, returns, eta, tau), _naive_ob(theta, returns, eta, tau), rtol=0, atol=1e-12)
    torch.testing.assert_close(
        pgpe_optimal_baseline(theta, returns, eta, tau, lw), _naive_ob(theta, returns, eta, tau, lw.exp()), rtol=0, atol=1e-12
    )
    b_eta, b_tau = pgpe_optimal_baseline_blockwise(theta, returns, eta, tau, lw)
    torch.testing.assert_close(b_eta, _naive_ob(theta, returns, eta, tau, lw.exp(), "eta"), rtol=0, atol=1e-12)
    torch.testing.assert_close(b_tau, _naive_ob(theta, returns, eta, tau, lw.exp(), "tau"), rtol=0, atol=1e-12)


def test_per_coordinate_baseline_is_the_optimal_baseline_of_each_coordinate(gen):
    theta, returns, eta, tau = _problem(gen)
    b_eta, b_tau = pgpe_optimal_baseline_per_coordinate(theta, returns, eta, tau)
    assert b_eta.shape == (3, 1, 4) and b_tau.shape == (3, 1, 4)
    for i in range(4):  # Thm 3.4 on the 1-D problem of coordinate i
        one = (theta[..., i : i + 1], returns, eta[..., i : i + 1], tau[..., i : i + 1])
        be, bt = pgpe_optimal_baseline_blockwise(*one)
        torch.testing.assert_close(b_eta[:, 0, i], be, rtol=0, atol=1e-12)
        torch.testing.assert_close(b_tau[:, 0, i], bt, rtol=0, atol=1e-12)
    g = pgpe_gradient(theta, returns, eta, tau, (b_eta, b_tau))
    ref = _naive_gradient(theta, returns, eta, tau, lambda m, k, i: b_eta[m, 0, i], lambda m, k, i: b_tau[m, 0, i])
    torch.testing.assert_close(g.eta, ref[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(g.tau, ref[1], rtol=0, atol=1e-12)


def test_leave_one_out_baselines_exclude_their_own_sample(gen):
    theta, returns, eta, tau = _problem(gen, n=5)
    loo = pgpe_optimal_baseline(theta, returns, eta, tau, leave_one_out=True)
    for k in range(5):
        keep = [j for j in range(5) if j != k]
        ref = pgpe_optimal_baseline(theta[:, keep], returns[:, keep], eta, tau)
        torch.testing.assert_close(loo[:, k], ref, rtol=0, atol=1e-12)


def _symmetric(gen, batch=(3,), p=5, d=4):
    eta = torch.randn(*batch, d, generator=gen, dtype=D64)
    tau = 0.3 + torch.rand(*batch, d, generator=gen, dtype=D64)
    eps = tau.unsqueeze(-2) * torch.randn(*batch, p, d, generator=gen, dtype=D64)
    theta = torch.cat([eta.unsqueeze(-2) + eps, eta.unsqueeze(-2) - eps], -2)
    returns = torch.randn(*batch, 2 * p, generator=gen, dtype=D64)
    return theta, returns, eta, tau, eps


def test_symmetric_gradient_is_the_corrected_formula(gen):
    """§3.4.1 with the τ² erratum: ∇η = 1/P Σ ε(R⁺−R⁻)/(2τ²); ∇τ = 1/P Σ g(θ⁺)((R⁺+R⁻)/2 − b)."""
    theta, returns, eta, tau, eps = _symmetric(gen)
    p = eps.shape[-2]
    rp, rm = returns[..., :p], returns[..., p:]
    b = 0.3
    g = symmetric_pgpe_gradient(theta, returns, eta, tau, b)
    ref_eta = (eps * ((rp - rm)[..., None]) / (2 * tau.unsqueeze(-2) ** 2)).mean(-2)
    ref_tau = (((eps**2 - tau.unsqueeze(-2) ** 2) / tau.unsqueeze(-2) ** 3) * ((rp + rm) / 2 - b)[..., None]).mean(-2)
    torch.testing.assert_close(g.eta, ref_eta, rtol=0, atol=1e-12)
    torch.testing.assert_close(g.tau, ref_tau, rtol=0, atol=1e-12)


def test_symmetric_equals_plain_estimator_over_the_pairs(gen):
    """On mirrored samples the SyS estimator is the plain estimator over all 2P samples (the η
    baseline cancels), which is what makes it unbiased."""
    theta, returns, eta, tau, _ = _symmetric(gen)
    for b in (0.0, 1.3):
        s = symmetric_pgpe_gradient(theta, returns, eta, tau, b)
        g = pgpe_gradient(theta, returns, eta, tau, b)
        torch.testing.assert_close(s.eta, g.eta, rtol=0, atol=1e-12)
        torch.testing.assert_close(s.tau, g.tau, rtol=0, atol=1e-12)
    # and the τ-block optimal baseline of SyS is the blockwise b^τ over all samples
    torch.testing.assert_close(
        symmetric_optimal_baseline(theta, returns, eta, tau), pgpe_optimal_baseline_blockwise(theta, returns, eta, tau)[1], rtol=0, atol=1e-12
    )


def test_symmetric_rejects_unpaired_or_odd_samples(gen):
    theta, returns, eta, tau, _ = _symmetric(gen)
    with pytest.raises(ValueError, match="mirror images"):
        symmetric_pgpe_gradient(theta.flip(-2)[..., :, :] + 0.1, returns, eta, tau)
    with pytest.raises(ValueError, match="even number"):
        symmetric_pgpe_gradient(theta[..., :-1, :], returns[..., :-1], eta, tau)


def test_all_equal_returns_give_exactly_zero_with_baselines(gen):
    theta, _, eta, tau = _problem(gen, n=10)
    returns = torch.full((3, 10), -17.43, dtype=D64)
    for b in (
        pgpe_optimal_baseline(theta, returns, eta, tau),
        pgpe_optimal_baseline(theta, returns, eta, tau, leave_one_out=True),
        pgpe_optimal_baseline_per_coordinate(theta, returns, eta, tau),
        pgpe_optimal_baseline_blockwise(theta, returns, eta, tau, torch.randn(3, 10, generator=gen, dtype=D64)),
    ):
        g = pgpe_gradient(theta, returns, eta, tau, b)
        assert torch.equal(g.eta, torch.zeros_like(eta)) and torch.equal(g.tau, torch.zeros_like(tau))


def test_nan_return_is_a_clear_error(gen):
    theta, returns, eta, tau = _problem(gen)
    returns[1, 4] = float("nan")
    with pytest.raises(ValueError, match=r"returns contains a non-finite value nan at index \(1, 4\)"):
        pgpe_gradient(theta, returns, eta, tau)


def test_shape_mismatches_name_the_expected_shapes(gen):
    theta, returns, eta, tau = _problem(gen)
    with pytest.raises(ValueError, match=r"theta must have shape \[\*B, N, d\] = \[3, N, 4\].*got \(3, 6, 5\)"):
        pgpe_gradient(torch.zeros(3, 6, 5, dtype=D64), returns, eta, tau)
    with pytest.raises(ValueError, match=r"returns must have shape \[\*B, N\] = \[3, 6\]; got \(3, 5\)"):
        pgpe_gradient(theta, returns[:, :5], eta, tau)
    with pytest.raises(ValueError, match=r"eta and tau must have the same shape"):
        pgpe_gradient(theta, returns, eta, tau[:2])
    with pytest.raises(ValueError, match=r"log_weights must have shape \[\*B, N\] = \[3, 6\]"):
        pgpe_gradient(theta, returns, eta, tau, log_weights=torch.zeros(6, dtype=D64))


@pytest.mark.parametrize("bad", [0.0, -0.5])
def test_nonpositive_tau_is_an_error(gen, bad):
    theta, returns, eta, tau = _problem(gen)
    tau[2, 1] = bad
    with pytest.raises(ValueError, match=r"tau must be > 0.*index \(2, 1\)"):
        pgpe_gradient(theta, returns, eta, tau)


def test_trials_are_independent(gen):
    """Batched trials give the same result as each trial alone."""
    theta, returns, eta, tau = _problem(gen, batch=(2, 3))
    b = pgpe_optimal_baseline(theta, returns, eta, tau)
    g = pgpe_gradient(theta, returns, eta, tau, b)
    gb = pgpe_gradient(theta[1, 2], returns[1, 2], eta[1, 2], tau[1, 2], pgpe_optimal_baseline(theta[1, 2], returns[1, 2], eta[1, 2], tau[1, 2]))
    torch.testing.assert_close(g.eta[1, 2], gb.eta, rtol=0, atol=1e-13)
    torch.testing.assert_close(g.tau[1, 2], gb.tau, rtol=0, atol=1e-13)
