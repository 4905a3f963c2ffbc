"""Fitness shaping (centered ranks) and the natural-gradient scale of p(θ|ρ)."""

from __future__ import annotations

import torch

from pgpe_rl.estimators import centered_ranks, hyper_score, natural_gradient_scale


def _naive_ranks(r: torch.Tensor) -> torch.Tensor:
    n = r.numel()
    out = torch.empty(n, dtype=torch.float64)
    for i in range(n):
        smaller = sum(1 for j in range(n) if r[j] < r[i])
        equal = sum(1 for j in range(n) if r[j] == r[i])
        out[i] = (smaller + (equal - 1) / 2) / (n - 1) - 0.5
    return out


def test_centered_ranks_match_a_naive_count_with_ties(gen):
    r = torch.randint(0, 5, (3, 9), generator=gen).to(torch.float64)
    u = centered_ranks(r)
    for m in range(3):
        torch.testing.assert_close(u[m], _naive_ranks(r[m]), rtol=0, atol=1e-15)
    assert torch.allclose(u.sum(-1), torch.zeros(3, dtype=torch.float64), atol=1e-12)


def test_centered_ranks_large_n_path_equals_the_pairwise_formula(gen):
    r = torch.randint(0, 50, (2, 3000), generator=gen).to(torch.float64)  # N > 2048: sort path, ties
    less = (r.unsqueeze(-1) > r.unsqueeze(-2)).sum(-1).to(torch.float64)
    equal = (r.unsqueeze(-1) == r.unsqueeze(-2)).sum(-1).to(torch.float64)
    torch.testing.assert_close(centered_ranks(r), (less + 0.5 * (equal - 1)) / 2999 - 0.5, rtol=0, atol=1e-12)


def test_equal_returns_have_zero_utility_and_monotone_invariance(gen):
    assert torch.equal(centered_ranks(torch.full((2, 5), -17.43)), torch.zeros(2, 5))
    r = torch.randn(4, 7, generator=gen)
    torch.testing.assert_close(centered_ranks(r), centered_ranks(torch.exp(3 * r) - 100))


def test_natural_gradient_scale_is_the_inverse_fisher(gen):
    """E[f fᵀ] of the Gaussian hyper-policy is diag(1/τ², 2/τ²): the scale is its inverse."""
    eta, tau = torch.zeros(1, 3, dtype=torch.float64), torch.tensor([[0.5, 1.0, 2.0]], dtype=torch.float64)
    theta = eta + tau * torch.randn(1, 400_000, 3, generator=gen, dtype=torch.float64)
    f_eta, f_tau = hyper_score(theta, eta, tau)
    s_eta, s_tau = natural_gradient_scale(tau)
    torch.testing.assert_close((f_eta.square().mean(-2) * s_eta), torch.ones(1, 3, dtype=torch.float64), rtol=0.02, atol=0)
    torch.testing.assert_close((f_tau.square().mean(-2) * s_tau), torch.ones(1, 3, dtype=torch.float64), rtol=0.02, atol=0)
