"""Tests written for the last surviving mutants of the estimators' input checks and two shape
mutants (``docs/testing.md``): every message is matched whole (``^…$``), each condition of a
check is met alone, and batched results equal the per-trial ones. The mutants each test kills
are named in its docstring (mutmut's names, ``estimators.reinforce.x__validate__mutmut_N`` as
``_validate N``)."""

from __future__ import annotations

import math
import re

import pytest
import torch

from pgpe_rl.estimators import pgpe_gradient, reinforce_gradient, reinforce_optimal_baseline
from pgpe_rl.estimators.bounds import inverse_variance_trace

D64 = torch.float64


def _episodes(gen, batch=(2,), n=4, t=3, ell=2, k=1):
    action = torch.randn(*batch, n, t, k, generator=gen, dtype=D64)
    features = torch.randn(*batch, n, t, ell, generator=gen, dtype=D64)
    mu = torch.randn(*batch, ell, k, generator=gen, dtype=D64)
    sigma = 0.5 + torch.rand(*batch, k, generator=gen, dtype=D64)
    returns = torch.randn(*batch, n, generator=gen, dtype=D64)
    return action, features, mu, sigma, returns


def _raises(message: str, fn, *args):
    with pytest.raises(ValueError, match="^" + re.escape(message) + "$"):
        fn(*args)


def test_reinforce_shape_errors_are_whole_and_each_condition_alone(gen):
    """_validate 1, 9–11 (mu/sigma), 17, 18, 28–39 (features), 43–46 (action)."""
    a, f, mu, s, r = _episodes(gen)
    _raises("mu must have shape [*B, ℓ, k] and sigma [*B, k]; got mu (2, 2, 1), sigma (2, 2)",
            reinforce_gradient, a, f, mu, s.expand(2, 2), r)  # mu.ndim ≥ 2, the sigma shape alone wrong
    _raises("features must have shape [*B, N, T, ℓ] = [2, N, T, 2]; got (3, 4, 3, 2)",
            reinforce_gradient, a, torch.zeros(3, 4, 3, 2, dtype=D64), mu, s, r)  # the batch alone wrong
    _raises("features must have shape [*B, N, T, ℓ] = [2, N, T, 2]; got (2, 4, 3, 5)",
            reinforce_gradient, a, torch.zeros(2, 4, 3, 5, dtype=D64), mu, s, r)  # ℓ alone wrong
    a1, f1, mu1, s1, r1 = _episodes(gen, batch=())
    _raises("features must have shape [*B, N, T, ℓ] = [N, T, 2]; got (4, 3, 7)",
            reinforce_gradient, a1, torch.zeros(4, 3, 7, dtype=D64), mu1, s1, r1)  # no trial dims
    a2, f2, mu2, s2, r2 = _episodes(gen, batch=(2, 5))
    _raises("features must have shape [*B, N, T, ℓ] = [2, 5, N, T, 2]; got (2, 5, 4, 3, 9)",
            reinforce_gradient, a2, torch.zeros(2, 5, 4, 3, 9, dtype=D64), mu2, s2, r2)  # two trial dims
    _raises("action must have shape [*B, N, T, k] = [2, 4, 3, 1]; got (2, 4, 3, 2)",
            reinforce_gradient, torch.zeros(2, 4, 3, 2, dtype=D64), f, mu, s, r)


def test_reinforce_sigma_zero_and_non_finite_inputs_are_named(gen):
    """_validate 49, 51 (σ = 0 accepted; the message lost), 52–55 and the like (the names of the
    non-finite inputs)."""
    a, f, mu, s, r = _episodes(gen)
    _raises("sigma must be > 0 everywhere; got min 0.0", reinforce_gradient, a, f, mu, torch.zeros_like(s), r)
    for name, i in (("action", 0), ("features", 1)):
        args = [a.clone(), f.clone(), mu, s, r]
        args[i][1, 2, 0, 0] = math.inf
        with pytest.raises(ValueError, match=rf"^{name} contains a non-finite value inf at index \(1, 2, 0, 0\)"):
            reinforce_gradient(*args)
    bad_mu, bad_sigma = mu.clone(), s.clone()
    bad_mu[1, 0, 0] = math.nan
    bad_sigma[0, 0] = math.inf  # > 0, so only the finiteness check names it
    with pytest.raises(ValueError, match=r"^mu contains a non-finite value nan at index \(1, 0, 0\)"):
        reinforce_gradient(a, f, bad_mu, s, r)
    with pytest.raises(ValueError, match=r"^sigma contains a non-finite value inf at index \(0, 0\)"):
        reinforce_gradient(a, f, mu, bad_sigma, r)


def test_hyper_parameter_and_sample_errors_are_whole(gen):
    """_checks.x_check_hyper_params 3, 4; x_check_samples 4 (the trial dims alone wrong), 20, 25,
    28, 30, 32, 33 (the expected shape printed), 41, 42 (N = 0)."""
    eta, tau = torch.zeros(2, 3, dtype=D64), torch.ones(2, 3, dtype=D64)
    r = torch.zeros(2, 4, dtype=D64)
    _raises("eta must have shape [*B, d], got a scalar of shape ()", pgpe_gradient,
            torch.zeros(4, 1, dtype=D64), torch.zeros(4, dtype=D64), torch.tensor(0.0, dtype=D64), torch.tensor(1.0, dtype=D64))
    _raises("theta must have shape [*B, N, d] = [2, N, 3] for eta of shape (2, 3); got (5, 4, 3)",
            pgpe_gradient, torch.zeros(5, 4, 3, dtype=D64), r, eta, tau)  # ndim right, the trial dims wrong
    eta2, tau2 = torch.zeros(2, 5, 3, dtype=D64), torch.ones(2, 5, 3, dtype=D64)
    _raises("theta must have shape [*B, N, d] = [2, 5, N, 3] for eta of shape (2, 5, 3); got (2, 5, 4, 7)",
            pgpe_gradient, torch.zeros(2, 5, 4, 7, dtype=D64), torch.zeros(2, 5, 4, dtype=D64), eta2, tau2)
    _raises("theta must have shape [*B, N, d] = [N, 3] for eta of shape (3,); got (4, 2)",
            pgpe_gradient, torch.zeros(4, 2, dtype=D64), torch.zeros(4, dtype=D64), eta[0], tau[0])
    _raises("theta holds no samples (N = 0); shape (2, 0, 3)", pgpe_gradient, torch.zeros(2, 0, 3, dtype=D64),
            torch.zeros(2, 0, dtype=D64), eta, tau)


def test_inverse_variance_trace_is_per_trial():
    """bounds.x_inverse_variance_trace__mutmut_1 (summed over every dim)."""
    tau = torch.tensor([[1.0, 2.0], [0.5, 1.0]], dtype=D64)
    assert inverse_variance_trace(tau).tolist() == [1.25, 5.0]


def test_reinforce_optimal_baseline_over_two_trial_dims_is_per_trial(gen):
    """reinforce.x_reinforce_optimal_baseline__mutmut_26 (the score norm summed over dim +2, a
    record dim when *B has two dims): the batched baseline is each trial's own."""
    a, f, mu, s, r = _episodes(gen, batch=(2, 3), k=2)
    b = reinforce_optimal_baseline(a, f, mu, s, r)
    for i in range(2):
        for j in range(3):
            one = reinforce_optimal_baseline(a[i, j], f[i, j], mu[i, j], s[i, j], r[i, j])
            torch.testing.assert_close(b[i, j], one, rtol=1e-12, atol=0)
