"""The toy task's closed forms against Monte Carlo of the env, and the true gradients against the
estimators' means and finite differences (they are the bias reference of Table 3.1)."""

from __future__ import annotations

import pytest
import torch

from pgpe_rl.collectors import collect_gaussian
from pgpe_rl.envs import IdentityFeatures, ToyEnv
from pgpe_rl.estimators import pgpe_gradient, reinforce_gradient
from pgpe_rl.experiments.ch3_toy import one_thread
from pgpe_rl.experiments.common import toy_returns
from pgpe_rl.experiments.toy_exact import (
    toy_gaussian_expected_return,
    toy_linear_expected_return,
    toy_pgpe_expected_return,
    toy_pgpe_true_gradient,
    toy_reinforce_true_gradient,
)

DT = torch.float64


@pytest.fixture(autouse=True)
def _one_thread():
    with one_thread():  # small tensors: one intra-op thread is much faster on a busy machine
        yield
K = 4.0  # |MC mean − exact| within K standard errors


@pytest.mark.parametrize("horizon", [10, 20])
def test_linear_expected_return_matches_the_env(horizon):
    theta = torch.tensor([-2.3, -1.5, -0.8, -0.2, 0.3], dtype=DT)
    n = 20_000
    r = toy_returns(theta[:, None, None].expand(5, n, 1).contiguous(), horizon, 0.9, seed=11)
    se = r.std(-1) / n**0.5
    z = (r.mean(-1) - toy_linear_expected_return(theta, horizon, 0.9)).abs() / se
    assert bool((z < K).all()), z


def test_gaussian_expected_return_matches_the_env():
    mu = torch.tensor([-2.5, -1.5, -0.5], dtype=DT)
    sigma = torch.tensor([0.3, 1.0, 2.0], dtype=DT)
    n = 20_000
    env = ToyEnv(3 * n, dtype=DT, seed=5, state_bound=None)
    out = collect_gaussian(env, IdentityFeatures(1), mu[:, None, None], sigma[:, None], horizon=20, gamma=0.9,
                           generator=torch.Generator().manual_seed(6))
    se = out.returns.std(-1) / n**0.5
    z = (out.returns.mean(-1) - toy_gaussian_expected_return(mu, sigma, 20, 0.9)).abs() / se
    assert bool((z < K).all()), z


def test_gaussian_policy_with_small_sigma_tends_to_the_linear_policy():
    mu = torch.tensor([-1.7, -0.6], dtype=DT)
    close = toy_gaussian_expected_return(mu, torch.full_like(mu, 1e-6), 30, 0.9)
    torch.testing.assert_close(close, toy_linear_expected_return(mu, 30, 0.9), rtol=1e-10, atol=0)


def test_pgpe_expected_return_matches_monte_carlo_over_theta(gen):
    eta = torch.tensor([-1.5, -0.8, -0.1], dtype=DT)
    tau = torch.tensor([1.0, 0.3, 2.0], dtype=DT)
    n = 20_000
    theta = eta[:, None, None] + tau[:, None, None] * torch.randn(3, n, 1, generator=gen, dtype=DT)
    r = toy_returns(theta, 10, 0.9, seed=12)
    z = (r.mean(-1) - toy_pgpe_expected_return(eta, tau, 10, 0.9)).abs() / (r.std(-1) / n**0.5)
    assert bool((z < K).all()), z


def test_pgpe_expected_return_at_the_tau_floor_is_the_return_of_eta():
    eta = torch.tensor([-1.2, -0.6], dtype=DT)
    j = toy_pgpe_expected_return(eta, torch.full_like(eta, 0.05), 10, 0.9)
    f = toy_linear_expected_return(eta, 10, 0.9)
    # J(η, τ) = f(η) + τ² f''(η)/2 + O(τ⁴): a small, smooth correction
    assert bool(((j - f).abs() < 0.01).all()), (j, f)


def test_true_pgpe_gradient_is_the_finite_difference_of_j():
    eta, tau, h = torch.tensor([[-1.5]], dtype=DT), torch.tensor([[1.0]], dtype=DT), 1e-4
    g = toy_pgpe_true_gradient(eta, tau, 10, 0.9)
    j = lambda e, t: toy_pgpe_expected_return(e, t, 10, 0.9)  # noqa: E731
    fd_eta = (j(eta + h, tau) - j(eta - h, tau)) / (2 * h)
    fd_tau = (j(eta, tau + h) - j(eta, tau - h)) / (2 * h)
    torch.testing.assert_close(g.eta, fd_eta, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(g.tau, fd_tau, rtol=1e-6, atol=1e-8)


def test_true_pgpe_gradient_is_the_mean_of_the_plain_estimator(gen):
    runs, n = 400, 100
    eta, tau = torch.full((runs, 1), -1.5, dtype=DT), torch.ones(runs, 1, dtype=DT)
    theta = eta[:, None] + tau[:, None] * torch.randn(runs, n, 1, generator=gen, dtype=DT)
    g = pgpe_gradient(theta, toy_returns(theta, 10, 0.9, seed=13), eta, tau)
    truth = toy_pgpe_true_gradient(eta[:1], tau[:1], 10, 0.9)
    for est, true in ((g.eta, truth.eta), (g.tau, truth.tau)):
        z = (est.mean() - true).abs() / (est.std() / runs**0.5)
        assert z.item() < K, (est.mean(), true)


def test_true_reinforce_gradient_is_the_mean_of_the_plain_estimator():
    runs, n = 400, 100
    mu, sigma = torch.full((runs, 1, 1), -1.5, dtype=DT), torch.ones(runs, 1, dtype=DT)
    env = ToyEnv(runs * n, dtype=DT, seed=14, state_bound=None)
    out = collect_gaussian(env, IdentityFeatures(1), mu, sigma, horizon=10, gamma=0.9, generator=torch.Generator().manual_seed(15))
    g = reinforce_gradient(out.records["action"], out.records["features"], mu, sigma, out.returns)
    truth = toy_reinforce_true_gradient(mu[:1], sigma[:1], 10, 0.9)
    for est, true in ((g.mu.reshape(runs), truth.mu.reshape(())), (g.sigma.reshape(runs), truth.sigma.reshape(()))):
        z = (est.mean() - true).abs() / (est.std() / runs**0.5)
        assert z.item() < K, (est.mean(), true)
