"""The Gaussian hyper-policy p(θ|ρ) (§2.3.3)."""

from __future__ import annotations

import pytest
import torch

from pgpe_rl.distributions import GaussianHyperPolicy, LinearGaussianPolicyParams

D64 = torch.float64


def test_samples_have_the_right_moments_per_trial(gen):
    eta = torch.tensor([[0.0, 2.0], [-1.0, 0.5]], dtype=D64)
    tau = torch.tensor([[1.0, 0.1], [3.0, 0.5]], dtype=D64)
    hp = GaussianHyperPolicy(eta, tau)
    assert hp.batch_shape == (2,) and hp.dim == 2
    theta = hp.sample(200_000, gen)
    assert theta.shape == (2, 200_000, 2) and not theta.requires_grad
    se = tau / 200_000**0.5
    assert ((theta.mean(-2) - eta).abs() < 4 * se).all()
    # std of the sample std ≈ τ/√(2n)
    assert ((theta.std(-2) - tau).abs() < 4 * tau / (2 * 200_000) ** 0.5).all()


def test_symmetric_samples_layout(gen):
    hp = GaussianHyperPolicy(torch.randn(3, 4, generator=gen), 0.7)
    theta = hp.sample_symmetric(5, gen)
    assert theta.shape == (3, 10, 4)
    plus, minus = theta[..., :5, :], theta[..., 5:, :]
    torch.testing.assert_close(plus + minus, 2 * hp.eta.detach().unsqueeze(-2).expand(3, 5, 4), rtol=0, atol=1e-6)


def test_seeded_sampling_is_reproducible():
    hp = GaussianHyperPolicy(torch.zeros(5), 1.0)
    a = hp.sample(4, torch.Generator().manual_seed(3))
    b = hp.sample(4, torch.Generator().manual_seed(3))
    c = hp.sample(4, torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_log_prob_and_score(gen):
    hp = GaussianHyperPolicy(torch.randn(2, 3, generator=gen, dtype=D64), 0.5)
    theta = hp.sample(6, gen)
    ref = torch.distributions.Normal(hp.eta.detach().unsqueeze(-2), hp.tau.detach().unsqueeze(-2)).log_prob(theta).sum(-1)
    torch.testing.assert_close(hp.log_prob(theta).detach(), ref, rtol=0, atol=1e-12)
    hp.log_prob(theta).sum().backward()
    s_eta, s_tau = hp.score(theta)
    torch.testing.assert_close(hp.eta.grad, s_eta.sum(-2), rtol=0, atol=1e-12)
    torch.testing.assert_close(hp.tau.grad, s_tau.sum(-2), rtol=0, atol=1e-12)


def test_clamp_tau_in_place():
    hp = GaussianHyperPolicy(torch.zeros(2, 2), torch.tensor([[0.01, 1.0], [0.5, 0.04]]))
    n = hp.clamp_tau_()
    assert n.tolist() == [1, 1] and hp.tau.min().item() == pytest.approx(0.05)


def test_a_tau_that_does_not_broadcast_to_eta_is_refused_naming_both():
    with pytest.raises(ValueError, match=r"tau must be a number or broadcast to eta's shape \[\*B, d\] = \(2, 3\); got tau of shape \(4,\)"):
        GaussianHyperPolicy(torch.zeros(2, 3), tau=torch.ones(4))


@pytest.mark.parametrize("tau", [0.0, -1.0])
def test_nonpositive_tau0_is_rejected(tau):
    with pytest.raises(ValueError, match="tau must be > 0"):
        GaussianHyperPolicy(torch.zeros(3), tau)


def test_sample_counts_validated():
    hp = GaussianHyperPolicy(torch.zeros(3))
    with pytest.raises(ValueError, match="≥ 1"):
        hp.sample(0)
    with pytest.raises(ValueError, match="≥ 1"):
        hp.sample_symmetric(0)
    # the smallest counts are allowed: one θ (N = 1), one mirrored pair
    assert hp.sample(1).shape == (1, 3) and hp.sample_symmetric(1).shape == (2, 3)


def test_gaussian_policy_params():
    pol = LinearGaussianPolicyParams(torch.zeros(4, 3, 2), torch.tensor([0.01, 2.0]))
    assert pol.batch_shape == (4,) and pol.sigma.shape == (4, 2)
    assert LinearGaussianPolicyParams(torch.zeros(3, 2)).sigma.tolist() == [1.0, 1.0]  # σ₀ = 1 by default
    assert pol.clamp_sigma_().tolist() == [1, 1, 1, 1]
    with pytest.raises(ValueError, match="sigma must be > 0"):
        LinearGaussianPolicyParams(torch.zeros(3, 1), 0.0)


def test_gaussian_policy_params_refuse_what_the_hyper_policy_refuses():
    """A NaN M, an infinite σ or a floor ≤ 0 (GaussianHyperPolicy refused a NaN η; this took a NaN M
    before session 41)."""
    mu = torch.zeros(2, 3, 1)
    mu[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match=r"mu contains a non-finite value nan at index \(1, 2, 0\)"):
        LinearGaussianPolicyParams(mu)
    with pytest.raises(ValueError, match=r"sigma contains a non-finite value inf"):
        LinearGaussianPolicyParams(torch.zeros(3, 1), float("inf"))
    with pytest.raises(ValueError, match=r"sigma_floor must be > 0; got 0.0"):
        LinearGaussianPolicyParams(torch.zeros(3, 1), sigma_floor=0.0)
