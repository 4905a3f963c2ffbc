"""Score functions against autograd (§2.3.3 and the Gaussian policy of §2.3.1)."""

from __future__ import annotations

import pytest
import torch
from torch.func import grad, vmap

from pgpe_rl.estimators import hyper_log_prob, hyper_score, policy_log_prob, policy_score
from pgpe_rl.estimators.scores import hyper_log_prob_terms

D64 = torch.float64


class _HyperLogProbClosedForm(torch.autograd.Function):
    """log p(θ|ρ) whose backward is the closed-form score: gradcheck then tests the closed form
    itself against finite differences of the log-density."""

    @staticmethod
    def forward(ctx, theta, eta, tau):
        ctx.save_for_backward(theta, eta, tau)
        return hyper_log_prob(theta, eta, tau)

    @staticmethod
    def backward(ctx, g):
        theta, eta, tau = ctx.saved_tensors
        s_eta, s_tau = hyper_score(theta, eta, tau)
        g = g.unsqueeze(-1)
        # dlogp/dθ = −(θ−η)/τ² = −s_eta
        return -g * s_eta, (g * s_eta).sum(-2), (g * s_tau).sum(-2)


class _PolicyLogProbClosedForm(torch.autograd.Function):
    @staticmethod
    def forward(ctx, action, features, mu, sigma):
        ctx.save_for_backward(action, features, mu, sigma)
        return policy_log_prob(action, features, mu, sigma)

    @staticmethod
    def backward(ctx, g):
        action, features, mu, sigma = ctx.saved_tensors
        s_mu, s_sigma = policy_score(action, features, mu, sigma)
        batch = mu.ndim - 2
        sum_dims = tuple(range(batch, batch + 2))
        g_mu = (g[..., None, None] * s_mu).sum(sum_dims)
        g_sigma = (g[..., None] * s_sigma).sum(sum_dims)
        return None, None, g_mu, g_sigma


def _hyper_inputs(gen, batch=(2,), n=3, d=4):
    theta = torch.randn(*batch, n, d, generator=gen, dtype=D64)
    eta = torch.randn(*batch, d, generator=gen, dtype=D64)
    tau = 0.5 + torch.rand(*batch, d, generator=gen, dtype=D64)
    return theta, eta, tau


def test_hyper_log_prob_matches_torch_normal(gen):
    theta, eta, tau = _hyper_inputs(gen)
    ref = torch.distributions.Normal(eta.unsqueeze(-2), tau.unsqueeze(-2)).log_prob(theta).sum(-1)
    torch.testing.assert_close(hyper_log_prob(theta, eta, tau), ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(hyper_log_prob_terms(theta, eta, tau).sum(-1), hyper_log_prob(theta, eta, tau), rtol=0, atol=0)


def test_hyper_log_prob_gradcheck(gen):
    theta, eta, tau = (x.requires_grad_() for x in _hyper_inputs(gen))
    assert torch.autograd.gradcheck(hyper_log_prob, (theta, eta, tau))
    assert torch.autograd.gradgradcheck(hyper_log_prob, (theta, eta, tau))


def test_closed_form_hyper_score_gradcheck(gen):
    """gradcheck compares the closed-form scores (used as backward) with finite differences."""
    theta, eta, tau = (x.requires_grad_() for x in _hyper_inputs(gen))
    assert torch.autograd.gradcheck(_HyperLogProbClosedForm.apply, (theta, eta, tau))


def test_closed_form_hyper_score_fails_gradcheck_when_wrong(gen):
    """The check above can fail: a τ-score off by a factor is caught."""

    class Wrong(_HyperLogProbClosedForm):
        @staticmethod
        def backward(ctx, g):
            a, b, c = _HyperLogProbClosedForm.backward(ctx, g)
            return a, b, 1.01 * c

    theta, eta, tau = (x.requires_grad_() for x in _hyper_inputs(gen))
    assert not torch.autograd.gradcheck(Wrong.apply, (theta, eta, tau), raise_exception=False)


def test_hyper_score_matches_per_sample_vmap_grad(gen):
    theta, eta, tau = _hyper_inputs(gen, batch=(), n=7, d=5)

    def single(eta, tau, th):
        return hyper_log_prob(th[None], eta, tau)[0]

    g_eta, g_tau = vmap(grad(single, argnums=(0, 1)), in_dims=(None, None, 0))(eta, tau, theta)
    s_eta, s_tau = hyper_score(theta, eta, tau)
    torch.testing.assert_close(s_eta, g_eta, rtol=0, atol=1e-12)
    torch.testing.assert_close(s_tau, g_tau, rtol=0, atol=1e-12)
    # the formulas of §2.3.3, written out
    torch.testing.assert_close(s_eta, (theta - eta) / tau**2, rtol=0, atol=1e-12)
    torch.testing.assert_close(s_tau, ((theta - eta) ** 2 - tau**2) / tau**3, rtol=0, atol=1e-12)


def _policy_inputs(gen, batch=(2,), n=3, t=4, ell=5, k=2):
    features = torch.randn(*batch, n, t, ell, generator=gen, dtype=D64)
    mu = torch.randn(*batch, ell, k, generator=gen, dtype=D64)
    sigma = 0.5 + torch.rand(*batch, k, generator=gen, dtype=D64)
    action = torch.randn(*batch, n, t, k, generator=gen, dtype=D64)
    return action, features, mu, sigma


def test_policy_log_prob_matches_torch_normal(gen):
    action, features, mu, sigma = _policy_inputs(gen)
    mean = torch.einsum("bntl,blk->bntk", features, mu)
    ref = torch.distributions.Normal(mean, sigma[:, None, None, :]).log_prob(action).sum(-1)
    torch.testing.assert_close(policy_log_prob(action, features, mu, sigma), ref, rtol=0, atol=1e-12)


def test_policy_log_prob_gradcheck(gen):
    action, features, mu, sigma = _policy_inputs(gen)
    mu.requires_grad_()
    sigma.requires_grad_()
    assert torch.autograd.gradcheck(lambda m, s: policy_log_prob(action, features, m, s), (mu, sigma))
    assert torch.autograd.gradcheck(_PolicyLogProbClosedForm.apply, (action, features, mu, sigma))


def test_reinforce_per_step_score_equals_autograd(gen):
    """REINFORCE's per-step score (Eq. 2.2's summand) equals autograd of log π, step by step."""
    action, features, mu, sigma = _policy_inputs(gen, batch=(), n=3, t=6, ell=4, k=1)

    def step_logp(mu, sigma, a, f):
        return policy_log_prob(a[None, None], f[None, None], mu, sigma)[0, 0]

    flat_a, flat_f = action.reshape(-1, 1), features.reshape(-1, features.shape[-1])
    g_mu, g_sigma = vmap(grad(step_logp, argnums=(0, 1)), in_dims=(None, None, 0, 0))(mu, sigma, flat_a, flat_f)
    s_mu, s_sigma = policy_score(action, features, mu, sigma)
    torch.testing.assert_close(s_mu.reshape(g_mu.shape), g_mu, rtol=0, atol=1e-12)
    torch.testing.assert_close(s_sigma.reshape(g_sigma.shape), g_sigma, rtol=0, atol=1e-12)
    # the formulas of §2.3.1 (scalar action)
    resid = action[..., 0] - features @ mu[:, 0]
    torch.testing.assert_close(s_mu[..., 0], (resid / sigma**2)[..., None] * features, rtol=0, atol=1e-12)
    torch.testing.assert_close(s_sigma[..., 0], (resid**2 - sigma**2) / sigma**3, rtol=0, atol=1e-12)


def test_trajectory_scores_equal_autograd_of_the_trajectory_log_prob(gen):
    """Σₜ ∇ log π per trajectory (Eq. 2.2's eligibility), computed as one matmul Φᵀ(resid/σ²)
    without the per-step scores, equals autograd of Σₜ log π and the sum of the per-step scores,
    with trial dims and k > 1 (the 9-DoF reach's shape)."""
    from pgpe_rl.estimators import trajectory_scores

    action, features, mu, sigma = _policy_inputs(gen, batch=(2, 3), n=4, t=7, ell=5, k=3)
    s_mu, s_sigma = trajectory_scores(action, features, mu, sigma)
    assert s_mu.shape == (2, 3, 4, 5, 3) and s_sigma.shape == (2, 3, 4, 3)
    p_mu, p_sigma = policy_score(action, features, mu, sigma)
    torch.testing.assert_close(s_mu, p_mu.sum(-3), rtol=0, atol=1e-12)
    torch.testing.assert_close(s_sigma, p_sigma.sum(-2), rtol=0, atol=1e-12)
    mu_r, sigma_r = mu.clone().requires_grad_(), sigma.clone().requires_grad_()
    logp = policy_log_prob(action, features, mu_r, sigma_r).sum(-1)  # [*B, n]
    for n in range(4):
        g_mu, g_sigma = torch.autograd.grad(logp[..., n].sum(), (mu_r, sigma_r), retain_graph=True)
        torch.testing.assert_close(s_mu[..., n, :, :], g_mu, rtol=0, atol=1e-12)
        torch.testing.assert_close(s_sigma[..., n, :], g_sigma, rtol=0, atol=1e-12)


@pytest.mark.parametrize("fn", [hyper_log_prob, hyper_log_prob_terms, hyper_score])
def test_hyper_density_and_score_refuse_samples_of_the_wrong_shape(fn):
    """θ must be [*B, N, d] for ρ [*B, d]. Before session 41 θ [2, 3] against η [2, 3] (one
    sample per trial, without the N axis) broadcast to a [2, 2] result of wrong values, and a
    wrong d gave torch's bare broadcast error."""
    eta, tau = torch.zeros(2, 3, dtype=torch.float64), torch.ones(2, 3, dtype=torch.float64)
    for theta in (torch.zeros(2, 3), torch.zeros(2, 5, 4), torch.zeros(4, 5, 3)):
        with pytest.raises(ValueError, match=r"theta must have shape \[\*B, N, d\] = \[2, N, 3\] .*got theta \(" + ", ".join(map(str, theta.shape))):
            fn(theta.double(), eta, tau)
    with pytest.raises(ValueError, match=r"tau \(2, 4\)"):
        fn(torch.zeros(2, 5, 3, dtype=torch.float64), eta, torch.ones(2, 4, dtype=torch.float64))
    # one sample set against several ρ broadcasts, as the mixture of samplers takes it
    out = hyper_log_prob(torch.zeros(1, 5, 3, dtype=torch.float64), eta, tau)
    assert out.shape == (2, 5)
    torch.testing.assert_close(out, hyper_log_prob(torch.zeros(2, 5, 3, dtype=torch.float64), eta, tau), rtol=0, atol=0)
