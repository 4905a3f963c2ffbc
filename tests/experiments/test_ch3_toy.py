"""The Chapter 3 toy helpers: the estimates at a fixed ρ are unbiased where the theory says so,
batching over γ is the same computation, and the training helper moves ρ the way the thesis'
update does."""

from __future__ import annotations

import pytest
import torch

from pgpe_rl.experiments.ch3_toy import METHODS, fixed_rho_gradients, one_thread, stream_seed, train_toy
from pgpe_rl.experiments.toy_exact import (
    toy_pgpe_expected_return,
    toy_pgpe_true_gradient,
    toy_reinforce_true_gradient,
)

DT = torch.float64


@pytest.fixture(autouse=True)
def _one_thread():
    with one_thread():  # small tensors: one intra-op thread is much faster on a busy machine
        yield
K = 4.0


def _truth(family: str, horizon: int = 10) -> tuple[float, float]:
    if family == "reinforce":
        g = toy_reinforce_true_gradient(torch.full((1, 1, 1), -1.5, dtype=DT), torch.ones(1, 1, dtype=DT), horizon, 0.9)
        return g.mu.item(), g.sigma.item()
    g = toy_pgpe_true_gradient(torch.full((1, 1), -1.5, dtype=DT), torch.ones(1, 1, dtype=DT), horizon, 0.9)
    return g.eta.item(), g.tau.item()


@pytest.mark.parametrize("name,warmup", [("REINFORCE", 100), ("PGPE", 100), ("PGPE-MB", 100), ("PGPE-MB", 0), ("PGPE-MB-SyS", 100)])
def test_estimators_without_a_plug_in_baseline_are_unbiased(name, warmup):
    # The sampler and the env draw from separate streams; with one seed for both, s₁ equalled the
    # noise of θ and every estimate here was biased by several standard errors.
    m = METHODS[name]
    g_mean, g_std = fixed_rho_gradients(m, -1.5, 1.0, runs=400, episodes=50, horizon=10, gammas=[0.9], seed=3, mb_warmup=warmup)
    for est, true in zip((g_mean[0], g_std[0]), _truth(m.family)):
        z = abs(est.mean().item() - true) / (est.std().item() / 400**0.5)
        assert z < K, (name, est.mean().item(), true)


def test_the_symmetric_eta_block_does_not_depend_on_the_baseline():
    a = fixed_rho_gradients(METHODS["PGPE-MB-SyS"], -1.5, 1.0, runs=20, episodes=20, horizon=10, gammas=[0.9], seed=4)
    b = fixed_rho_gradients(METHODS["PGPE-OB-SyS"], -1.5, 1.0, runs=20, episodes=20, horizon=10, gammas=[0.9], seed=4)
    torch.testing.assert_close(a[0], b[0], rtol=0, atol=0)
    assert not torch.equal(a[1], b[1])


@pytest.mark.parametrize("name", ["REINFORCE-OB", "PGPE-MB", "PGPE-OB-SyS"])
def test_a_batch_of_discount_factors_is_the_separate_computations(name):
    kw = dict(runs=8, episodes=10, horizon=10, seed=5)
    both = fixed_rho_gradients(METHODS[name], -1.5, 1.0, gammas=[0.5, 0.9], **kw)
    for i, gam in enumerate((0.5, 0.9)):
        one = fixed_rho_gradients(METHODS[name], -1.5, 1.0, gammas=[gam], **kw)
        torch.testing.assert_close(both[0][i], one[0][0])
        torch.testing.assert_close(both[1][i], one[1][0])


def test_stream_seeds_differ_per_stream_and_repeat():
    assert stream_seed(0, "env") != stream_seed(0, "sampler")
    assert stream_seed(7, "env") == stream_seed(7, "env")


def test_pgpe_ob_climbs_j_and_probes_share_the_path():
    eta0 = torch.tensor([-1.6, -0.1], dtype=DT)
    res = train_toy(METHODS["PGPE-OB"], eta0, 1.0, iterations=20, episodes=10, horizon=10, gamma=0.9, lr=0.1, seed=6, probes=5)
    assert res.mean.shape == (21, 2) and res.grad_var.shape == (20, 2)
    assert bool((res.grad_var > 0).all())
    step = torch.hypot(res.mean.diff(dim=0), res.std.diff(dim=0))
    torch.testing.assert_close(step, torch.full_like(step, 0.1))  # ε = c/‖∇Ĵ‖: every step has length c
    j = toy_pgpe_expected_return(res.mean, res.std, 10, 0.9)
    assert bool((j[-1] > j[0] + 0.5).all()), j[[0, -1]]


def test_plug_in_optimal_baseline_with_one_episode_never_moves():
    # b* estimated from one sample is that sample's return, so R − b* = 0 (fig3_4 documents it)
    res = train_toy(METHODS["PGPE-OB"], torch.tensor([-1.0], dtype=DT), 1.0, iterations=3, episodes=1, horizon=10, gamma=0.9, lr=0.1, seed=7)
    assert bool((res.mean == -1.0).all()) and bool((res.std == 1.0).all())


def test_reinforce_and_fixed_step_rule():
    res = train_toy(METHODS["REINFORCE-OB"], torch.tensor([-1.6], dtype=DT), 1.0, iterations=3, episodes=10, horizon=10, gamma=0.9,
                    lr=0.01, seed=8, step_rule="fixed")
    assert res.mean.shape == (4, 1) and bool(torch.isfinite(res.mean).all())
    with pytest.raises(ValueError, match="step_rule"):
        train_toy(METHODS["PGPE"], torch.tensor([-1.0], dtype=DT), 1.0, iterations=1, episodes=2, horizon=5, gamma=0.9, lr=0.1, seed=0, step_rule="adam")
