"""The shared machinery of the Chapter 4 toy experiments: methods as estimator calls, the true
gradient, the learning loop, the angle, the contour interpolation."""

from __future__ import annotations

import math

import pytest
import torch

from pgpe_rl.estimators import hyper_log_prob, pgpe_gradient, pgpe_optimal_baseline
from pgpe_rl.estimators.pgpe import RhoGradient
from pgpe_rl.experiments.common import toy_returns
from pgpe_rl.experiments.fig4_3 import interpolate
from pgpe_rl.experiments.toy_reuse import (
    TOY_METHODS,
    draw_theta,
    generator,
    learn,
    method_gradient,
    signed_angle_deg,
    stream_seed,
    true_gradient,
)

DT = torch.float64


def _samples(b=5, n=12, eta=-0.8, tau=0.7, seed=0):
    e, t = torch.full((b, 1), eta, dtype=DT), torch.full((b, 1), tau, dtype=DT)
    th = draw_theta(e, t, n, generator(seed, "t"))
    return e, t, th, toy_returns(th, 10, 0.9, seed=seed), hyper_log_prob(th, e, t)


def test_true_gradient_is_plain_pgpe_on_its_samples_and_reports_its_mc_variance():
    e, t = torch.full((2, 1), -0.8, dtype=DT), torch.full((2, 1), 0.5, dtype=DT)
    g, var = true_gradient(e, t, 400, 10, 0.9, seed=3)
    th = draw_theta(e, t, 400, generator(3, "true_theta"))
    r = toy_returns(th, 10, 0.9, seed=stream_seed(3, "true_env"))
    want = pgpe_gradient(th, r, e, t)
    torch.testing.assert_close(g.eta, want.eta)
    torch.testing.assert_close(g.tau, want.tau)
    f = (th[..., 0] + 0.8) / 0.25
    torch.testing.assert_close(var.eta[:, 0], (r * f).var(-1) / 400)


def test_on_policy_methods_use_only_the_newest_samples():
    e, t, th, r, lq = _samples(n=12)
    for name, b in (("PGPE", 0.0), ("PGPE-OB", None)):
        g, lw = method_gradient(TOY_METHODS[name], th, r, lq, e, t, n_new=4)
        new = (th[:, -4:], r[:, -4:])
        base = pgpe_optimal_baseline(*new, e, t) if b is None else b
        want = pgpe_gradient(*new, e, t, base)
        assert lw is None
        torch.testing.assert_close(g.eta, want.eta)
        torch.testing.assert_close(g.tau, want.tau)


@pytest.mark.parametrize("ob", [False, True])
def test_iw_equals_niw_when_every_sample_was_drawn_from_the_current_rho(ob):
    # log w = 0 exactly when ρ′ = ρ: IW-PGPE(-OB) is then NIW-PGPE(-OB), bit for bit
    e, t, th, r, lq = _samples()
    niw, _ = method_gradient(TOY_METHODS["NIW-PGPE-OB" if ob else "NIW-PGPE"], th, r, lq, e, t, 4)
    iw, lw = method_gradient(TOY_METHODS["IW-PGPE-OB" if ob else "IW-PGPE"], th, r, lq, e, t, 4)
    assert bool((lw == 0).all())
    assert torch.equal(niw.eta, iw.eta) and torch.equal(niw.tau, iw.tau)


def test_iw_weights_each_sample_against_the_rho_that_drew_it():
    e1, t1, th1, r1, lq1 = _samples(eta=-1.6, tau=1.0, seed=1)
    e2, t2, th2, r2, lq2 = _samples(eta=-0.8, tau=0.5, seed=2)
    th, r, lq = torch.cat([th1, th2], -2), torch.cat([r1, r2], -1), torch.cat([lq1, lq2], -1)
    _, lw = method_gradient(TOY_METHODS["IW-PGPE"], th, r, lq, e2, t2, 12)
    want = torch.cat([hyper_log_prob(th1, e2, t2) - hyper_log_prob(th1, e1, t1), torch.zeros_like(lq2)], -1)
    torch.testing.assert_close(lw, want)


def test_signed_angle_counter_clockwise_positive():
    ref = RhoGradient(torch.tensor([[1.0], [1.0], [1.0], [0.0]]), torch.tensor([[0.0], [0.0], [0.0], [-2.0]]))
    g = RhoGradient(torch.tensor([[0.0], [0.0], [-3.0], [1.0]]), torch.tensor([[2.0], [-2.0], [0.0], [0.0]]))
    torch.testing.assert_close(signed_angle_deg(g, ref), torch.tensor([90.0, -90.0, 180.0, 90.0]))


def test_learn_is_seeded_takes_thesis_steps_and_records_weights():
    eta0, tau0 = torch.full((3, 1), -1.6, dtype=DT), torch.ones(3, 1, dtype=DT)
    kw = dict(n=5, iterations=4, horizon=10, gamma=0.9, seed=7)
    a = learn(TOY_METHODS["IW-PGPE-OB"], eta0, tau0, **kw)
    b = learn(TOY_METHODS["IW-PGPE-OB"], eta0, tau0, **kw)
    assert torch.equal(a.eta, b.eta) and torch.equal(a.tau, b.tau)
    steps = ((a.eta[1:] - a.eta[:-1]).square() + (a.tau[1:] - a.tau[:-1]).square()).sqrt()
    torch.testing.assert_close(steps, torch.full_like(steps, 0.1))  # τ stays far above its floor here
    assert bool((a.max_weight[0] == 1).all()) and bool((a.max_weight >= 1).all())
    niw = learn(TOY_METHODS["NIW-PGPE"], eta0, tau0, **kw)
    assert bool((niw.max_weight == 1).all())


def test_learn_along_the_true_gradient_shares_the_path_between_methods():
    eta0, tau0 = torch.full((2, 1), -0.5, dtype=DT), torch.ones(2, 1, dtype=DT)
    kw = dict(n=5, iterations=3, horizon=10, gamma=0.9, seed=1, follow_true_gradient=500)
    a = learn(TOY_METHODS["IW-PGPE"], eta0, tau0, **kw)
    b = learn(TOY_METHODS["IW-PGPE-OB"], eta0, tau0, **kw)
    assert torch.equal(a.eta, b.eta) and torch.equal(a.max_weight, b.max_weight)


def test_interpolate_is_exact_on_nodes_and_linear_between():
    ea, ta = torch.linspace(-2, 0, 5, dtype=DT), torch.linspace(0.1, 1.0, 4, dtype=DT)
    E, T = torch.meshgrid(ea, ta, indexing="ij")
    grid = 3.0 * E - 2.0 * T + 1.0  # bilinear interpolation reproduces an affine function
    pe = torch.tensor([-2.0, -1.3, -0.2, 0.0], dtype=DT)
    pt = torch.tensor([0.1, 0.55, 0.95, 1.0], dtype=DT)
    torch.testing.assert_close(interpolate(grid, ea, ta, pe, pt), 3.0 * pe - 2.0 * pt + 1.0)
    # outside the box: clamped to its edge
    torch.testing.assert_close(interpolate(grid, ea, ta, torch.tensor([1.0], dtype=DT), torch.tensor([2.0], dtype=DT)),
                               torch.tensor([3.0 * 0 - 2.0 * 1.0 + 1.0], dtype=DT))
    assert math.isfinite(float(interpolate(grid, ea, ta, torch.tensor([-5.0], dtype=DT), torch.tensor([0.0], dtype=DT))))
