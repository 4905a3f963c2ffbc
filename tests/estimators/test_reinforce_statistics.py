"""The statistics form of REINFORCE (Eq. 2.2, §3.3.1, §4.3.2): from G = Σₜ φₜφₜᵀ, B = Σₜ φₜaₜᵀ,
A = Σₜ aₜ⊙aₜ and T, the log-likelihood, scores, log-weights and optimal baseline equal the
trajectory form's; the scores are autograd's gradient of the log-likelihood and pass gradcheck
as a closed form; and on humanoid-like data (ℓ = 18, k = 9, T = 100, σ at the floor 0.05) the
rounding of A − 2MᵀB + MᵀGM stays within the bounds the module docstring states."""

from __future__ import annotations

import itertools

import pytest
import torch

from pgpe_rl.estimators import (
    policy_log_prob,
    reinforce_gradient,
    reinforce_optimal_baseline,
    self_normalize_log_weights,
    trajectory_log_weights,
    trajectory_scores,
)
from pgpe_rl.estimators.reinforce import (
    TrajectoryStatistics,
    statistics_log_prob,
    statistics_log_weights,
    statistics_optimal_baseline,
    statistics_scores,
    statistics_terms,
    trajectory_statistics,
)

D64 = torch.float64


def _problem(gen, batch=(2,), n=7, t=6, ell=3, k=2, sigma_scale=1.0, off=0.4):
    """Trajectories of behaviour policies (M′, σ′) near the target (M, σ), and their Σₜ log π′."""
    mu = torch.randn(*batch, ell, k, generator=gen, dtype=D64)
    sigma = sigma_scale * (0.5 + torch.rand(*batch, k, generator=gen, dtype=D64))
    mu_b = mu + off * torch.randn(mu.shape, generator=gen, dtype=D64)
    sigma_b = sigma * (1 + off)
    f = torch.randn(*batch, n, t, ell, generator=gen, dtype=D64)
    a = f @ mu_b.unsqueeze(-3) + sigma_b[..., None, None, :] * torch.randn(*batch, n, t, k, generator=gen, dtype=D64)
    log_q = policy_log_prob(a, f, mu_b, sigma_b).sum(-1)
    returns = -(a - 0.3).square().sum((-1, -2))
    return a, f, mu, sigma, log_q, returns


def _close(x, y, rtol=1e-12):
    """|x − y| ≤ rtol·max|y| (relative to the quantity's scale, not per element)."""
    x, y = x.detach(), y.detach()
    scale = y.abs().max().clamp_min(1e-300)
    assert float((x - y).abs().max() / scale) <= rtol, float((x - y).abs().max() / scale)


# -- the statistics themselves ----------------------------------------------------------------------


def test_statistics_are_the_sums_over_the_steps(gen):
    a, f, *_ = _problem(gen)
    g, b, s = trajectory_statistics(a, f)
    ref_g = torch.einsum("...ti,...tj->...ij", f, f)
    ref_b = torch.einsum("...ti,...tj->...ij", f, a)
    _close(g, ref_g, 1e-14)
    _close(b, ref_b, 1e-14)
    _close(s, a.square().sum(-2), 1e-14)
    assert g.shape == (2, 7, 3, 3) and b.shape == (2, 7, 3, 2) and s.shape == (2, 7, 2)
    assert torch.equal(g, g.transpose(-1, -2))  # exactly symmetric


def test_statistics_do_not_depend_on_the_memory_layout(gen):
    """Equal values give equal bits whether the steps are stored [N, T] or as a view of [T, N]
    (the two collection engines' layouts)."""
    a, f, *_ = _problem(gen, batch=())
    a_t = a.transpose(0, 1).contiguous().transpose(0, 1)
    f_t = f.transpose(0, 1).contiguous().transpose(0, 1)
    assert not a_t.is_contiguous()
    for x, y in zip(trajectory_statistics(a, f), trajectory_statistics(a_t, f_t)):
        assert torch.equal(x, y)


# -- the statistics form equals the trajectory form ---------------------------------------------------


@pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
def test_terms_equal_the_trajectory_form(gen, batch):
    a, f, mu, sigma, log_q, _ = _problem(gen, batch=batch)
    stats = trajectory_statistics(a, f)
    terms = statistics_terms(stats, a.shape[-2], mu, sigma, log_q)
    s_mu, s_sigma = trajectory_scores(a, f, mu, sigma)
    _close(terms.log_prob, policy_log_prob(a, f, mu, sigma).sum(-1))
    _close(terms.score_mu, s_mu)
    _close(terms.score_sigma, s_sigma)
    _close(terms.log_weights, trajectory_log_weights(a, f, mu, sigma, log_q))
    assert statistics_terms(stats, a.shape[-2], mu, sigma).log_weights is None
    # the single-purpose functions are the same numbers
    assert torch.equal(statistics_log_prob(stats, a.shape[-2], mu, sigma), terms.log_prob)
    assert all(torch.equal(x, y) for x, y in zip(statistics_scores(stats, a.shape[-2], mu, sigma), (terms.score_mu, terms.score_sigma)))
    assert torch.equal(statistics_log_weights(stats, a.shape[-2], mu, sigma, log_q), terms.log_weights)


@pytest.mark.parametrize("weighted,loo", list(itertools.product([False, True], [False, True])))
def test_optimal_baseline_equals_the_trajectory_form(gen, weighted, loo):
    a, f, mu, sigma, log_q, r = _problem(gen, batch=(3,))
    lw = trajectory_log_weights(a, f, mu, sigma, log_q) if weighted else None
    b = statistics_optimal_baseline(trajectory_statistics(a, f), a.shape[-2], mu, sigma, r, lw, loo)
    _close(b, reinforce_optimal_baseline(a, f, mu, sigma, r, lw, loo))
    assert b.shape == ((3, 7) if loo else (3,))


def test_toy_shape_one_feature_one_action(gen):
    """ℓ = k = 1 (the toy task): the 1×1 products of policy_mean's shortcut, same numbers."""
    a, f, mu, sigma, log_q, r = _problem(gen, batch=(4,), ell=1, k=1, t=30)
    terms = statistics_terms(trajectory_statistics(a, f), 30, mu, sigma, log_q)
    _close(terms.log_weights, trajectory_log_weights(a, f, mu, sigma, log_q))
    _close(terms.score_sigma, trajectory_scores(a, f, mu, sigma)[1])


# -- the scores are the gradient of the log-likelihood ---------------------------------------------


def test_autograd_of_the_log_likelihood_is_the_closed_form_score(gen):
    a, f, mu, sigma, _, _ = _problem(gen)
    stats = trajectory_statistics(a, f)
    mu, sigma = mu.clone().requires_grad_(), sigma.clone().requires_grad_()
    terms = statistics_terms(stats, a.shape[-2], mu, sigma)
    w = torch.randn(terms.log_prob.shape, generator=gen, dtype=D64)
    g_mu, g_sigma = torch.autograd.grad((w * terms.log_prob).sum(), (mu, sigma))
    _close(g_mu, (w[..., None, None] * terms.score_mu).sum(-3))
    _close(g_sigma, (w[..., None] * terms.score_sigma).sum(-2))


def test_per_trajectory_steps_are_the_sums_over_the_steps_taken(gen):
    """Episodes that end early (env=gym): trajectory n took Lₙ ≤ T steps, its steps after the end
    zero in φ and a. With steps = L ``[*B, N]`` every term is that of the trajectory cut at Lₙ:
    the log-likelihood Σ_{t<Lₙ} log π (policy_log_prob over the steps taken), the scores
    autograd's gradient of it, the log-weights against the behaviour policy's Σ_{t<Lₙ} log π′,
    and b*; with every Lₙ = T the bits of steps = T. A padded step counted as taken would add
    −log σ − ½ log 2π to the likelihood and −1/σ to the σ-score."""
    a, f, mu, sigma, _, _ = _problem(gen, n=7, t=6)
    length = torch.tensor([[6, 1, 3, 5, 2, 6, 4], [2, 6, 6, 1, 3, 3, 5]])
    taken = torch.arange(6) < length.unsqueeze(-1)  # [*B, N, T]
    a, f = a * taken.unsqueeze(-1), f * taken.unsqueeze(-1)
    mu_b = mu + 0.3
    sigma_b = sigma * 1.2
    log_q = (policy_log_prob(a, f, mu_b, sigma_b) * taken).sum(-1)
    returns = torch.randn(length.shape, generator=gen, dtype=D64)
    stats = trajectory_statistics(a, f)
    mu_g, sigma_g = mu.clone().requires_grad_(), sigma.clone().requires_grad_()
    terms = statistics_terms(stats, length, mu_g, sigma_g, log_q)
    want = (policy_log_prob(a, f, mu_g, sigma_g) * taken).sum(-1)
    _close(terms.log_prob, want)
    _close(terms.log_weights, want - log_q)
    w = torch.randn(length.shape, generator=gen, dtype=D64)
    g_mu, g_sigma = torch.autograd.grad((w * want).sum(), (mu_g, sigma_g))
    _close((w[..., None, None] * terms.score_mu).sum(-3), g_mu)
    _close((w[..., None] * terms.score_sigma).sum(-2), g_sigma)
    # b* over the scores of the cut trajectories (as reinforce_optimal_baseline's formula)
    q = terms.score_mu.detach().square().sum((-1, -2)) + terms.score_sigma.detach().square().sum(-1)
    _close(statistics_optimal_baseline(stats, length, mu, sigma, returns), (q * returns).sum(-1) / q.sum(-1))
    full = torch.full_like(length, 6)
    for x, y in zip(statistics_terms(stats, full, mu, sigma, log_q), statistics_terms(stats, 6, mu, sigma, log_q)):
        assert torch.equal(x, y)
    with pytest.raises(ValueError, match=r"steps \(T per trajectory\) must be >= 1"):
        statistics_terms(stats, length - 1, mu, sigma)
    with pytest.raises(ValueError, match=r"must be an integer tensor of shape \[\*B, N\] = \[2, 7\]"):
        statistics_terms(stats, length[:, :3], mu, sigma)


class _LogProbClosedForm(torch.autograd.Function):
    """statistics_log_prob with the closed-form scores as its backward: gradcheck then tests the
    scores against finite differences of the log-likelihood."""

    @staticmethod
    def forward(ctx, gram, fa, asq, mu, sigma, steps):
        ctx.save_for_backward(gram, fa, asq, mu, sigma)
        ctx.steps = steps
        return statistics_log_prob((gram, fa, asq), steps, mu, sigma)

    @staticmethod
    def backward(ctx, g):
        gram, fa, asq, mu, sigma = ctx.saved_tensors
        s_mu, s_sigma = statistics_scores((gram, fa, asq), ctx.steps, mu, sigma)
        return None, None, None, (g[..., None, None] * s_mu).sum(-3), (g[..., None] * s_sigma).sum(-2), None


def test_closed_form_scores_pass_gradcheck(gen):
    a, f, mu, sigma, _, _ = _problem(gen, n=4, t=5)
    gram, fa, asq = trajectory_statistics(a, f)
    mu, sigma = mu.clone().requires_grad_(), sigma.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda m, s: _LogProbClosedForm.apply(gram, fa, asq, m, s, 5), (mu, sigma))
    assert torch.autograd.gradcheck(lambda m, s: statistics_log_prob((gram, fa, asq), 5, m, s), (mu, sigma))


# -- accuracy on humanoid-like data (the module docstring's numbers) -------------------------------


@pytest.mark.parametrize("sigma,off", [(0.05, 0.0), (0.05, 0.3), (0.5, 0.0)])
def test_rounding_on_humanoid_like_data_is_within_the_stated_bounds(gen, sigma, off):
    """ℓ = 18, k = 9, T = 100, |a| ~ 1, σ at the floor: Aⱼ/Qⱼ ~ 400 on-policy. Bounds ~10-30× the
    worst seen over the docstring's 27 cases (log-weights 6e-11 absolute, score_sigma 3e-12,
    ∇θĴ 3e-11 relative); float32 statistics would miss them by orders of magnitude."""
    ell, k, t, n = 18, 9, 100, 60
    f = torch.randn(1, n, t, ell, generator=gen, dtype=D64)
    mu = torch.randn(1, ell, k, generator=gen, dtype=D64) / ell**0.5
    sig = sigma * (1 + 0.2 * torch.rand(1, k, generator=gen, dtype=D64))
    mu_b = mu + off * torch.randn(mu.shape, generator=gen, dtype=D64) / ell**0.5
    sig_b = sig * (1 + off)
    a = f @ mu_b.unsqueeze(-3) + sig_b[:, None, None, :] * torch.randn(1, n, t, k, generator=gen, dtype=D64)
    log_q = policy_log_prob(a, f, mu_b, sig_b).sum(-1)
    r = -(a - 0.3).square().sum((-1, -2))
    stats = trajectory_statistics(a, f)
    terms = statistics_terms(stats, t, mu, sig, log_q)
    lp = policy_log_prob(a, f, mu, sig).sum(-1)
    s_mu, s_sigma = trajectory_scores(a, f, mu, sig)
    lw = trajectory_log_weights(a, f, mu, sig, log_q)

    def per_record(x, y, dims):
        return float(((x - y).square().sum(dims).sqrt() / y.square().sum(dims).sqrt()).max())

    assert float(((terms.log_prob - lp).abs() / lp.abs()).max()) < 1e-12
    assert float((terms.log_weights - lw).abs().max()) < 1e-9
    assert per_record(terms.score_mu, s_mu, (-1, -2)) < 1e-12
    assert per_record(terms.score_sigma, s_sigma, (-1,)) < 1e-10
    b = reinforce_optimal_baseline(a, f, mu, sig, r, lw)
    b_s = statistics_optimal_baseline(stats, t, mu, sig, r, terms.log_weights)
    assert float(((b_s - b).abs() / b.abs()).max()) < 1e-11
    # self-normalised weights (off-policy at σ = 0.05 the raw ones underflow to 0), each form's own
    lw, lw_s = self_normalize_log_weights(lw), self_normalize_log_weights(terms.log_weights)
    g = reinforce_gradient(a, f, mu, sig, r, b, lw)
    c = lw_s.exp() * (r - b_s.unsqueeze(-1))
    g_mu, g_sigma = (c[..., None, None] * terms.score_mu).mean(-3), (c[..., None] * terms.score_sigma).mean(-2)
    err = ((g_mu - g.mu).square().sum() + (g_sigma - g.sigma).square().sum()).sqrt()
    assert float(err / g.norm().squeeze()) < 1e-9
    if off == 0.0:  # on-policy: log w ≈ 0, to the rounding of the statistics form (not exactly)
        assert float(terms.log_weights.abs().max()) < 1e-9


# -- bad input -------------------------------------------------------------------------------------


def test_errors_name_the_field(gen):
    a, f, mu, sigma, log_q, r = _problem(gen)
    stats = trajectory_statistics(a, f)
    gram, fa, asq = stats
    with pytest.raises(ValueError, match=r"action \[\*B, N, T, k\] and features \[\*B, N, T, ℓ\] must agree"):
        trajectory_statistics(a[..., :-1, :], f)
    bad = f.clone()
    bad[0, 1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match=r"features contains a non-finite value nan at index \(0, 1, 2, 0\)"):
        trajectory_statistics(a, bad)
    with pytest.raises(ValueError, match=r"gram must have shape \[\*B, N, ℓ, ℓ\] = \[2, N, 3, 3\]; got \(2, 7, 2, 2\)"):
        statistics_terms((gram[..., :2, :2], fa, asq), 6, mu, sigma)
    with pytest.raises(ValueError, match=r"features_action must have shape \[\*B, N, ℓ, k\] = \[2, 7, 3, 2\]"):
        statistics_terms((gram, fa[..., :1], asq), 6, mu, sigma)
    with pytest.raises(ValueError, match=r"action_sq must have shape \[\*B, N, k\] = \[2, 7, 2\]"):
        statistics_terms((gram, fa, asq[:, :3]), 6, mu, sigma)
    for steps in (0, 2.0, True):
        with pytest.raises(ValueError, match=r"steps \(T\) must be an int >= 1 or an integer tensor \[\*B, N\]; got"):
            statistics_terms(stats, steps, mu, sigma)
    with pytest.raises(ValueError, match=r"sigma must be > 0 everywhere; got min -1\.0"):
        statistics_terms(stats, 6, mu, torch.full_like(sigma, -1.0))
    with pytest.raises(ValueError, match=r"mu must have shape \[\*B, ℓ, k\] and sigma \[\*B, k\]"):
        statistics_terms(stats, 6, mu, sigma[..., :1])
    with pytest.raises(ValueError, match=r"stats must be \(gram, features_action, action_sq\); got 2 entries"):
        statistics_terms((gram, fa), 6, mu, sigma)
    inf = asq.clone()
    inf[1, 3, 0] = float("inf")
    with pytest.raises(ValueError, match=r"action_sq contains a non-finite value inf at index \(1, 3, 0\)"):
        statistics_terms((gram, fa, inf), 6, mu, sigma)
    with pytest.raises(ValueError, match=r"sample_log_prob must have shape \[\*B, N\] = \[2, 7\]"):
        statistics_log_weights(stats, 6, mu, sigma, log_q[:, :3])
    with pytest.raises(ValueError, match=r"returns must have shape"):
        statistics_optimal_baseline(stats, 6, mu, sigma, r[:, :3])
    with pytest.raises(ValueError, match=r"log_weights must have shape \[\*B, N\] = \[2, 7\]"):
        statistics_optimal_baseline(stats, 6, mu, sigma, r, log_q[:, :3])
    assert isinstance(stats, TrajectoryStatistics)


def test_finite_statistics_whose_sum_overflows_are_accepted(gen):
    """The finiteness check sums first (a finite sum: every entry finite) and checks entry by entry
    only when the sum is not finite: entries of 1e308 whose sum overflows are still accepted."""
    a, f, mu, sigma, _, _ = _problem(gen)
    gram, fa, asq = trajectory_statistics(a, f)
    big = torch.full_like(asq, 1e308)
    assert not torch.isfinite(big.sum())
    terms = statistics_terms((gram, fa, big), 6, mu, sigma)
    assert terms.log_prob.shape == (2, 7)
