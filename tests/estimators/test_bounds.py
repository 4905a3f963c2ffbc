"""The variance bounds (Thms 3.1–3.7, 4.1, 4.3, Cor. 4.4): formulas, and Monte-Carlo on the toy task."""

from __future__ import annotations

import math

import pytest
import torch

from pgpe_rl.estimators import (
    hyper_log_prob,
    hyper_score,
    iw_pgpe_ob_reduction_bounds,
    iw_pgpe_ob_variance_upper_bounds,
    iw_pgpe_variance_upper_bounds,
    log_importance_weight_range,
    log_importance_weights,
    ob_variance_upper_bounds,
    pgpe_gradient,
    pgpe_ob_reduction_bounds,
    pgpe_variance_upper_bounds,
    reinforce_ob_reduction_bounds,
    reinforce_variance_bounds,
)
from pgpe_rl.estimators.bounds import inverse_variance_trace

D64 = torch.float64
TAU = torch.tensor([0.5, 2.0], dtype=D64)  # B = 4 + 0.25
H2 = ((1 - 0.9**10) / (1 - 0.9)) ** 2


def test_formulas_against_hand_computed_values():
    b = 4.25
    assert inverse_variance_trace(TAU).item() == pytest.approx(b)
    up = pgpe_variance_upper_bounds(2.0, 0.9, 10, TAU, 50)  # Thm 3.1
    assert up.eta.item() == pytest.approx(4 * H2 * b / 50) and up.tau.item() == pytest.approx(2 * 4 * H2 * b / 50)
    lo, hi = pgpe_ob_reduction_bounds(1.0, 2.0, 0.9, 10, TAU, 50)  # Thm 3.5
    assert lo.item() == pytest.approx(H2 * b / 50) and hi.item() == pytest.approx(4 * H2 * b / 50)
    rb = reinforce_variance_bounds(1.0, 2.0, 0.9, 10, 0.5, 50, 3.0, 7.0)  # Thm 3.2
    scale = H2 / (50 * 0.25)
    assert rb.mu_lower.item() == pytest.approx(scale * (3.0 - 7.0 * 4 / (2 * math.pi)))
    assert rb.mu_upper.item() == pytest.approx(scale * 7.0 * 4) and rb.sigma_upper.item() == pytest.approx(scale * 2 * 10 * 4)
    lo, hi = reinforce_ob_reduction_bounds(1.0, 2.0, 0.9, 10, 0.5, 50, 3.0, 7.0)  # Thm 3.6
    assert lo.item() == pytest.approx(scale * 3.0) and hi.item() == pytest.approx(scale * 4 * 7.0)
    ob = ob_variance_upper_bounds(1.0, 2.0, 0.9, 10, TAU, 0.5, 50, 3.0, 7.0)  # Thm 3.7
    assert ob.pgpe.item() == pytest.approx(H2 * 3 * b / 50) and ob.reinforce.item() == pytest.approx(scale * (4 * 7.0 - 3.0))
    iw = iw_pgpe_variance_upper_bounds(2.0, 0.9, 10, TAU, 50, 3.0)  # Thm 4.1
    assert iw.eta.item() == pytest.approx(4 * H2 * b * 3 / 50) and iw.tau.item() == pytest.approx(2 * iw.eta.item())
    red = iw_pgpe_ob_reduction_bounds(1.0, 2.0, 0.9, 10, TAU, 50, 0.5, 3.0)  # Thm 4.3
    assert red.lower.eta.item() == pytest.approx(H2 * b * 0.5 / 50) and red.lower.tau.item() == pytest.approx(2 * H2 * b * 0.5 / 50)
    assert red.upper.eta.item() == pytest.approx(4 * H2 * b * 3 / 50) and red.upper.tau.item() == pytest.approx(2 * 4 * H2 * b * 3 / 50)
    cor = iw_pgpe_ob_variance_upper_bounds(1.0, 2.0, 0.9, 10, TAU, 50, 0.5, 3.0)  # Cor. 4.4
    assert cor.eta.item() == pytest.approx(H2 * b * (4 * 3 - 0.5) / 50) and cor.tau.item() == pytest.approx(2 * cor.eta.item())
    # γ = 1: the discounted horizon is T
    assert pgpe_variance_upper_bounds(1.0, 1.0, 7, TAU, 1).eta.item() == pytest.approx(49 * b)


def _toy_returns(theta: torch.Tensor, gen: torch.Generator, t_len=10, gamma=0.9) -> torch.Tensor:
    """The toy system of §3.4.1, written from the equations: s₁ ~ N(0,1), a = θs,
    r = exp(−s²/2 − a²/2) + 1 ∈ (1, 2], s' = s + a + ε, ε ~ N(0, 0.5²)."""
    th = theta[..., 0]
    s = torch.randn(th.shape, generator=gen, dtype=D64)
    ret = torch.zeros_like(th)
    for t in range(t_len):
        a = th * s
        ret = ret + gamma**t * (torch.exp(-0.5 * s**2 - 0.5 * a**2) + 1)
        s = s + a + 0.5 * torch.randn(th.shape, generator=gen, dtype=D64)
    return ret


def _block_var(g: torch.Tensor) -> torch.Tensor:
    return g.var(0).sum()


def test_thm_3_1_and_3_5_hold_on_the_toy_task(gen):
    m, n = 20_000, 10
    eta, tau = torch.tensor([-1.5], dtype=D64), torch.tensor([1.0], dtype=D64)
    theta = eta + tau * torch.randn(m, n, 1, generator=gen, dtype=D64)
    r = _toy_returns(theta, gen)
    e, t = eta.expand(m, 1), tau.expand(m, 1)
    g0 = pgpe_gradient(theta, r, e, t)
    up = pgpe_variance_upper_bounds(2.0, 0.9, 10, tau, n)
    assert _block_var(g0.eta) <= up.eta and _block_var(g0.tau) <= up.tau
    # Thm 3.5: the η-block optimal baseline (population value from an independent sample)
    big = eta + tau * torch.randn(1, 1_000_000, 1, generator=gen, dtype=D64)
    rb = _toy_returns(big, gen)
    f_eta, _ = hyper_score(big, eta.expand(1, 1), tau.expand(1, 1))
    q = f_eta.square().sum(-1)
    b_eta = ((q * rb).sum() / q.sum()).item()
    g_b = pgpe_gradient(theta, r, e, t, (b_eta, 0.0))
    reduction = _block_var(g0.eta) - _block_var(g_b.eta)
    lo, hi = pgpe_ob_reduction_bounds(1.0, 2.0, 0.9, 10, tau, n)
    assert lo < reduction < hi, (lo, reduction, hi)


@pytest.mark.parametrize("case", ["wider", "narrower"])
def test_thm_4_1_4_3_and_cor_4_4_hold_on_the_toy_task(gen, case):
    """With ρ′ wider than ρ the weights are bounded above (w_max finite: Thm 4.1, upper bounds
    of Thm 4.3, Cor. 4.4); with ρ′ narrower they are bounded below (w_min > 0: lower bounds of
    Thm 4.3). w_min, w_max are the exact extremes of :func:`log_importance_weight_range`."""
    m, n = 20_000, 10
    eta, tau = torch.tensor([-0.8], dtype=D64), torch.tensor([0.5], dtype=D64)
    eta_p, tau_p = (torch.tensor([-1.0], dtype=D64), torch.tensor([0.8], dtype=D64)) if case == "wider" else (
        torch.tensor([-0.9], dtype=D64), torch.tensor([0.45], dtype=D64))
    lo_w, hi_w = (x.exp().item() for x in log_importance_weight_range(eta, tau, eta_p, tau_p))
    theta = eta_p + tau_p * torch.randn(m, n, 1, generator=gen, dtype=D64)
    r = _toy_returns(theta, gen)
    e, t = eta.expand(m, 1), tau.expand(m, 1)
    lw = log_importance_weights(theta, e, t, hyper_log_prob(theta, eta_p.expand(m, 1), tau_p.expand(m, 1)))
    g0 = pgpe_gradient(theta, r, e, t, log_weights=lw)
    # population block-optimal baselines under ρ′ (Thm 4.2 per block), from an independent sample
    big = eta_p + tau_p * torch.randn(1, 1_000_000, 1, generator=gen, dtype=D64)
    rb = _toy_returns(big, gen)
    w2 = 2 * log_importance_weights(big, eta.expand(1, 1), tau.expand(1, 1), hyper_log_prob(big, eta_p.expand(1, 1), tau_p.expand(1, 1)))
    f_eta, f_tau = hyper_score(big, eta.expand(1, 1), tau.expand(1, 1))
    b = [((w2.exp() * f.square().sum(-1) * rb).sum() / (w2.exp() * f.square().sum(-1)).sum()).item() for f in (f_eta, f_tau)]
    g_b = pgpe_gradient(theta, r, e, t, (b[0], b[1]), lw)
    red_eta = _block_var(g0.eta) - _block_var(g_b.eta)
    red_tau = _block_var(g0.tau) - _block_var(g_b.tau)
    bounds = iw_pgpe_ob_reduction_bounds(1.0, 2.0, 0.9, 10, tau, n, lo_w, hi_w)
    assert bounds.lower.eta <= red_eta <= bounds.upper.eta, (bounds, red_eta)
    assert bounds.lower.tau <= red_tau <= bounds.upper.tau, (bounds, red_tau)
    if case == "wider":
        assert math.isfinite(hi_w) and lo_w == 0.0
        up = iw_pgpe_variance_upper_bounds(2.0, 0.9, 10, tau, n, hi_w)
        assert _block_var(g0.eta) <= up.eta and _block_var(g0.tau) <= up.tau
        cor = iw_pgpe_ob_variance_upper_bounds(1.0, 2.0, 0.9, 10, tau, n, lo_w, hi_w)
        assert _block_var(g_b.eta) <= cor.eta and _block_var(g_b.tau) <= cor.tau
    else:
        assert lo_w > 0 and hi_w == math.inf
        assert red_eta >= bounds.lower.eta > 0
