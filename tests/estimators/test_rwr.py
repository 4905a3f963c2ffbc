"""RWR (§2.3.4) and R³: the M-step against closed-form weighted least squares, its EM
stationarity (which the printed σ² formula fails: the 1/T erratum), the reward transforms, and the
population EM update of a Gaussian bandit."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pgpe_rl.estimators import policy_log_prob, rwr_return_log_weights, rwr_update, statistics_rwr_update
from pgpe_rl.estimators.reinforce import trajectory_statistics

from ..conftest import standard_error_check

D64 = torch.float64


def _records(gen, batch=(3,), n=8, t=6, ell=4, k=2):
    f = torch.randn(*batch, n, t, ell, generator=gen, dtype=D64)
    a = torch.randn(*batch, n, t, k, generator=gen, dtype=D64)
    u = torch.rand(*batch, n, generator=gen, dtype=D64)
    return a, f, u


def test_mean_is_the_weighted_least_squares_fit(gen):
    """M̂ = argmin Σₙ uₙ Σₜ ‖aₜⁿ − Mᵀφₜⁿ‖²: numpy's lstsq on the N·T rows scaled by √uₙ; σ̂² the
    u-weighted mean over episodes of Σₜ residual² / T."""
    a, f, u = _records(gen)
    mu, sigma = rwr_update(a, f, u.log(), ridge=0.0)
    n, t, ell = f.shape[-3:]
    for b in range(3):
        sw = np.sqrt(np.repeat(u[b].numpy(), t))[:, None]
        x, y = f[b].reshape(n * t, ell).numpy(), a[b].reshape(n * t, -1).numpy()
        want = np.linalg.lstsq(sw * x, sw * y, rcond=None)[0]
        np.testing.assert_allclose(mu[b].numpy(), want, rtol=1e-10, atol=1e-12)
        resid = y - x @ want
        var = (np.repeat(u[b].numpy(), t)[:, None] * resid**2).sum(0) / (t * u[b].sum().item())
        np.testing.assert_allclose(sigma[b].numpy() ** 2, var, rtol=1e-10)
    mu2, sigma2 = rwr_update(a, f, u.log())  # the default ridge moves it by O(1e-6) only
    assert ((mu2 - mu).norm() / mu.norm()) < 1e-5 and ((sigma2 - sigma).norm() / sigma.norm()) < 1e-5


def test_update_maximises_the_em_bound_only_with_the_per_step_sigma(gen):
    """∇θ Σₙ uₙ Σₜ log π(aₜⁿ|sₜⁿ; θ) = 0 at the update (the M-step of §2.3.4). The printed σ²
    (no 1/T) is not stationary: it is T times the maximiser."""
    a, f, u = _records(gen)
    for per_step in (True, False):
        mu, sigma = rwr_update(a, f, u.log(), ridge=0.0, sigma_per_step=per_step)
        mu, sigma = mu.clone().requires_grad_(True), sigma.clone().requires_grad_(True)
        (u * policy_log_prob(a, f, mu, sigma).sum(-1)).sum().backward()
        torch.testing.assert_close(mu.grad, torch.zeros_like(mu), rtol=0, atol=1e-10)
        if per_step:
            torch.testing.assert_close(sigma.grad, torch.zeros_like(sigma), rtol=0, atol=1e-10)
        else:
            assert (sigma.grad.abs() > 1e-2).all()
    s1 = rwr_update(a, f, u.log(), sigma_per_step=True)[1]
    s2 = rwr_update(a, f, u.log(), sigma_per_step=False)[1]
    torch.testing.assert_close(s2.square(), f.shape[-2] * s1.square(), rtol=1e-12, atol=0)


def test_early_ending_episodes_maximise_the_em_bound_over_the_steps_taken(gen):
    """Episodes that end after Lₙ ≤ T steps (their later steps zero, as the collector pads them):
    from the statistics of the steps taken, the update is the stationary point of
    Σₙ uₙ Σ_{t<Lₙ} log π(aₜⁿ|sₜⁿ; θ) (autograd of torch's Normal over the steps taken, ridge 0),
    i.e. σ̂² divides by Σₙ uₙ Lₙ (by T it fails), and M̂ is numpy's lstsq on the rows taken."""
    a, f, u = _records(gen, n=10, t=9)
    n, t, ell = f.shape[-3:]
    lengths = torch.randint(1, t + 1, u.shape, generator=gen)
    lengths[..., 0] = t
    taken = (torch.arange(t) < lengths[..., None]).to(D64)
    a, f = a * taken[..., None], f * taken[..., None]
    mu, sigma = statistics_rwr_update(trajectory_statistics(a, f), lengths, u.log(), ridge=0.0)
    for b in range(3):
        rows = taken[b].reshape(-1) > 0
        sw = np.sqrt(np.repeat(u[b].numpy(), t))[rows.numpy(), None]
        x, y = f[b].reshape(n * t, ell)[rows].numpy(), a[b].reshape(n * t, -1)[rows].numpy()
        np.testing.assert_allclose(mu[b].numpy(), np.linalg.lstsq(sw * x, sw * y, rcond=None)[0], rtol=1e-9, atol=1e-11)
    mu, sigma = mu.clone().requires_grad_(True), sigma.clone().requires_grad_(True)
    dist = torch.distributions.Normal(f @ mu.unsqueeze(-3), sigma[..., None, None, :])
    (u * (dist.log_prob(a).sum(-1) * taken).sum(-1)).sum().backward()
    torch.testing.assert_close(mu.grad, torch.zeros_like(mu), rtol=0, atol=1e-9)
    torch.testing.assert_close(sigma.grad, torch.zeros_like(sigma), rtol=0, atol=1e-9)
    # the printed formula: Σₙ uₙ Qₙ / Σₙ uₙ without the 1/L
    _, printed = statistics_rwr_update(trajectory_statistics(a, f), lengths, u.log(), ridge=0.0, sigma_per_step=False)
    mean_length = (u * lengths).sum(-1) / u.sum(-1)
    torch.testing.assert_close(printed.square(), mean_length[:, None] * sigma.detach().square(), rtol=1e-10, atol=0)


def test_the_statistics_form_at_a_fixed_length_is_the_step_form(gen):
    """Every Lₙ = T (an int or a tensor of T): rwr_update's (M̂, σ̂) from the statistics, to
    rounding, with weights, without, and with a record excluded."""
    a, f, u = _records(gen)
    stats = trajectory_statistics(a, f)
    lw = u.log().clone()
    lw[..., 3] = -torch.inf
    for log_w in (u.log(), None, lw):
        want = rwr_update(a, f, log_w)
        for steps in (a.shape[-2], torch.full(u.shape, a.shape[-2])):
            got = statistics_rwr_update(stats, steps, log_w)
            torch.testing.assert_close(got[0], want[0], rtol=1e-10, atol=1e-12)
            torch.testing.assert_close(got[1], want[1], rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="steps"):
        statistics_rwr_update(stats, torch.ones(u.shape))
    with pytest.raises(ValueError, match="action_sq"):
        statistics_rwr_update((stats[0], stats[1], stats[2][..., :1]), 6)
    with pytest.raises(ValueError, match="log_weights"):
        statistics_rwr_update(stats, 6, lw[..., :-1])
    with pytest.raises(ValueError, match="gram"):
        statistics_rwr_update((stats[0] * torch.nan, stats[1], stats[2]), 6)


def test_weights_are_relative_and_zero_weights_drop_records(gen):
    a, f, u = _records(gen)
    ref = rwr_update(a, f, u.log())
    shifted = rwr_update(a, f, u.log() + 500.0)
    torch.testing.assert_close(ref[0], shifted[0], rtol=1e-10, atol=1e-12)
    lw = u.log().clone()
    lw[..., 2] = -torch.inf
    keep = torch.arange(u.shape[-1]) != 2
    dropped = rwr_update(a, f, lw)
    left_out = rwr_update(a[:, keep], f[:, keep], u[:, keep].log())
    torch.testing.assert_close(dropped[0], left_out[0], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(dropped[1], left_out[1], rtol=1e-10, atol=1e-12)
    # all weights zero: the documented fallback, the unweighted fit
    none = rwr_update(a, f, torch.full_like(lw, -torch.inf))
    plain = rwr_update(a, f, None)
    torch.testing.assert_close(none[0], plain[0], rtol=0, atol=0)


def test_population_em_update_of_a_gaussian_bandit(gen):
    """One step, φ = 1, π = N(m, s²), r(a) = exp(−(a − c)²/(2h²)) ≥ 0 (no transform needed). The
    exact EM update multiplies two Gaussians: m′ = (m h² + c s²)/(h² + s²), s′² = s² h²/(h² + s²)
    (Peters & Schaal 2007). The sample update over M batches of N matches it within 4 SE, and J
    increases (the monotone improvement of §2.3.4)."""
    m_trials, n = 400, 500
    m, s, c, h = 0.2, 1.0, 1.5, 0.8
    a = m + s * torch.randn(m_trials, n, 1, 1, generator=gen, dtype=D64)
    f = torch.ones(m_trials, n, 1, 1, dtype=D64)
    r = torch.exp(-(a[..., 0, 0] - c) ** 2 / (2 * h * h))
    lw, _ = rwr_return_log_weights(r, "none")
    mu, sigma = rwr_update(a, f, lw, ridge=0.0)
    est = torch.stack([mu[:, 0, 0], sigma[:, 0] ** 2], -1)
    truth = torch.tensor([(m * h * h + c * s * s) / (h * h + s * s), s * s * h * h / (h * h + s * s)], dtype=D64)
    z, se = standard_error_check(est, truth)
    assert (z < 4.0).all(), (est.mean(0), truth, se)
    assert (se < 0.02 * truth).all()

    def expected(mm, ss2):
        return h / math.sqrt(h * h + ss2) * math.exp(-((mm - c) ** 2) / (2 * (h * h + ss2)))

    assert expected(*truth.tolist()) > expected(m, s * s)


def test_reward_transforms():
    r = torch.tensor([[-17.43, -12.0, -9.0, -17.43], [-5.0, -5.0, -5.0, -5.0]], dtype=D64)
    lw, ref = rwr_return_log_weights(r, "shift")
    torch.testing.assert_close(ref, torch.tensor([-17.43, -5.0], dtype=D64))
    assert torch.isneginf(lw[0, [0, 3]]).all() and torch.isneginf(lw[1]).all()
    torch.testing.assert_close(lw[0, 1:3].exp(), torch.tensor([5.43, 8.43], dtype=D64))
    lw, ref = rwr_return_log_weights(r, "exp", beta=10.0)
    torch.testing.assert_close(ref, torch.tensor([-9.0, -5.0], dtype=D64))
    assert lw[0, 2] == 0 and torch.equal(lw[1], torch.zeros(4, dtype=D64))
    torch.testing.assert_close(lw[0, 0], torch.tensor(-10.0, dtype=D64))  # the worst: exp(−β)
    with pytest.raises(ValueError, match="needs returns ≥ 0"):
        rwr_return_log_weights(r, "none")
    lw, _ = rwr_return_log_weights(r.abs(), "none")
    torch.testing.assert_close(lw.exp(), r.abs())
    with pytest.raises(ValueError, match="transform must be"):
        rwr_return_log_weights(r, "square")  # type: ignore[arg-type]


def test_shapes_without_trial_dims_and_errors(gen):
    a, f, u = _records(gen, batch=())
    mu, sigma = rwr_update(a, f, u.log())
    assert mu.shape == (4, 2) and sigma.shape == (2,)
    with pytest.raises(ValueError, match=r"log_weights must have shape \[\*B, N\] = \[8\]"):
        rwr_update(a, f, u.log()[:3])
    with pytest.raises(ValueError, match="log_weights contains inf"):
        rwr_update(a, f, torch.full_like(u, math.inf))
    with pytest.raises(ValueError, match="features must have shape"):
        rwr_update(a[..., :3, :], f)


def test_non_finite_records_are_named(gen):
    a, f, u = _records(gen)
    bad = f.clone()
    bad[1, 2, 0, 3] = float("nan")
    with pytest.raises(ValueError, match=r"features contains a non-finite value nan at index \(1, 2, 0, 3\)"):
        rwr_update(a, bad, u.log())
    bad = a.clone()
    bad[0, 4, 1, 1] = float("inf")
    with pytest.raises(ValueError, match=r"action contains a non-finite value inf at index \(0, 4, 1, 1\)"):
        rwr_update(bad, f, u.log())
    # an inf feature made the solver fail first (torch's "linalg.eigh: failed to converge"),
    # with the default ridge and without one
    bad = f.clone()
    bad[1, 0, 2, 1] = float("inf")
    for ridge in (1e-6, 0.0):
        with pytest.raises(ValueError, match=r"features contains a non-finite value inf at index \(1, 0, 2, 1\)"):
            rwr_update(a, bad, u.log(), ridge=ridge)
