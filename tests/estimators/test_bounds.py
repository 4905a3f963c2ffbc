"""The variance bounds (Thms 3.1–3.7, 4.1, 4.3, Cor. 4.4): formulas, and Monte-Carlo on the toy task.

The Monte-Carlo tests assert only sides of a bound that can fail (a lower bound of 0 or an upper
bound of ∞ is asserted as such, from the theory, not tested against a measurement); their
measured/bound ratios over 20 seeds are in docs/testing.md."""

from __future__ import annotations

import math

import pytest
import torch

from pgpe_rl.estimators import (
    hyper_log_prob,
    iw_pgpe_ob_reduction_bounds,
    iw_pgpe_ob_variance_upper_bounds,
    iw_pgpe_variance_upper_bounds,
    log_importance_weight_range,
    log_importance_weights,
    ob_variance_upper_bounds,
    pgpe_gradient,
    pgpe_optimal_baseline_blockwise,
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


def _draw_toy(gen, eta_p, tau_p, m, n):
    theta = eta_p + tau_p * torch.randn(m, n, 1, generator=gen, dtype=D64)
    return theta, _toy_returns(theta, gen)


def thm_3_1_3_5_stats(gen) -> dict[str, float]:
    """Thm 3.1 (plain PGPE's variance ≤ the bound) and Thm 3.5 (the η-block optimal baseline's
    variance reduction between its bounds) on the toy task, as measured/bound ratios: each must be
    ≤ 1 (upper) or ≥ 1 (lower). The η-block b* is the library's
    (:func:`pgpe_optimal_baseline_blockwise`) from an independent sample of 10⁶."""
    m, n = 20_000, 10
    eta, tau = torch.tensor([-1.5], dtype=D64), torch.tensor([1.0], dtype=D64)
    theta, r = _draw_toy(gen, eta, tau, m, n)
    e, t = eta.expand(m, 1), tau.expand(m, 1)
    g0 = pgpe_gradient(theta, r, e, t)
    up = pgpe_variance_upper_bounds(2.0, 0.9, 10, tau, n)
    big, rb = _draw_toy(gen, eta, tau, 1, 1_000_000)
    b_eta, _ = pgpe_optimal_baseline_blockwise(big, rb, eta.expand(1, 1), tau.expand(1, 1))
    g_b = pgpe_gradient(theta, r, e, t, (b_eta.item(), 0.0))
    reduction = _block_var(g0.eta) - _block_var(g_b.eta)
    lo, hi = pgpe_ob_reduction_bounds(1.0, 2.0, 0.9, 10, tau, n)
    return {
        "thm3.1 var_eta/upper": (_block_var(g0.eta) / up.eta).item(),
        "thm3.1 var_tau/upper": (_block_var(g0.tau) / up.tau).item(),
        "thm3.5 reduction/upper": (reduction / hi).item(),
        "thm3.5 reduction/lower": (reduction / lo).item(),
    }


@pytest.mark.statistical
def test_thm_3_1_and_3_5_hold_on_the_toy_task(gen):
    s = thm_3_1_3_5_stats(gen)
    assert s["thm3.1 var_eta/upper"] <= 1 and s["thm3.1 var_tau/upper"] <= 1, s
    assert s["thm3.5 reduction/lower"] >= 1 >= s["thm3.5 reduction/upper"], s


# (η, τ) of the target ρ and (η′, τ′) of the sampling ρ′, d = 1:
# * wider: τ′ > τ, so the weights are bounded above (exact w_max finite, w_min = 0): Thm 4.1,
#   the upper side of Thm 4.3 and Cor. 4.4 can fail; the lower side of Thm 4.3 is 0 by theory.
# * narrower: τ′ < τ, so w_min > 0 and w_max = ∞: only the lower side of Thm 4.3 can fail.
# * near: ρ′ close to ρ with the thesis' empirical extremes (Table 4.1): both sides finite, the
#   measured reduction 11 ± 3 times the lower bound and 0.42 ± 0.004 times the upper one (20 seeds),
#   so both sides of Thm 4.3 can fail (a dropped b* fails the lower one).
IW_CASES = {
    "wider": ((-0.8, 0.5), (-1.0, 0.8)),
    "narrower": ((-0.8, 0.5), (-0.9, 0.45)),
    "near": ((-0.8, 0.75), (-0.85, 0.8)),
}


def thm_4_x_stats(gen, case: str) -> dict[str, float]:
    """Measured/bound ratios of Thm 4.1, 4.3 and Cor. 4.4 for one case of ``IW_CASES`` (only the
    sides that can fail). w_min, w_max are the exact extremes of :func:`log_importance_weight_range`
    (wider, narrower) or the extremes observed among the m·n samples (near, as Table 4.1). The
    per-block optimal baselines (Thm 4.2 per block, the ones the proof of Thm 4.3 uses) are the
    library's :func:`pgpe_optimal_baseline_blockwise` from an independent sample of 10⁶ from ρ′."""
    m, n = 20_000, 10
    (eta_v, tau_v), (eta_pv, tau_pv) = IW_CASES[case]
    eta, tau = torch.tensor([eta_v], dtype=D64), torch.tensor([tau_v], dtype=D64)
    eta_p, tau_p = torch.tensor([eta_pv], dtype=D64), torch.tensor([tau_pv], dtype=D64)
    theta, r = _draw_toy(gen, eta_p, tau_p, m, n)
    e, t = eta.expand(m, 1), tau.expand(m, 1)
    lw = log_importance_weights(theta, e, t, hyper_log_prob(theta, eta_p.expand(m, 1), tau_p.expand(m, 1)))
    if case == "near":
        lo_w, hi_w = lw.exp().min().item(), lw.exp().max().item()
    else:
        lo_w, hi_w = (x.exp().item() for x in log_importance_weight_range(eta, tau, eta_p, tau_p))
    g0 = pgpe_gradient(theta, r, e, t, log_weights=lw)
    big, rb = _draw_toy(gen, eta_p, tau_p, 1, 1_000_000)
    lw_big = log_importance_weights(big, eta.expand(1, 1), tau.expand(1, 1), hyper_log_prob(big, eta_p.expand(1, 1), tau_p.expand(1, 1)))
    b_eta, b_tau = pgpe_optimal_baseline_blockwise(big, rb, eta.expand(1, 1), tau.expand(1, 1), lw_big)
    g_b = pgpe_gradient(theta, r, e, t, (b_eta.item(), b_tau.item()), lw)
    red = {"eta": _block_var(g0.eta) - _block_var(g_b.eta), "tau": _block_var(g0.tau) - _block_var(g_b.tau)}
    bounds = iw_pgpe_ob_reduction_bounds(1.0, 2.0, 0.9, 10, tau, n, lo_w, hi_w)
    out = {"w_min": lo_w, "w_max": hi_w}
    for blk in ("eta", "tau"):
        if lo_w > 0:
            out[f"thm4.3 reduction_{blk}/lower"] = (red[blk] / getattr(bounds.lower, blk)).item()
        if math.isfinite(hi_w):
            out[f"thm4.3 reduction_{blk}/upper"] = (red[blk] / getattr(bounds.upper, blk)).item()
    if math.isfinite(hi_w):
        up = iw_pgpe_variance_upper_bounds(2.0, 0.9, 10, tau, n, hi_w)
        cor = iw_pgpe_ob_variance_upper_bounds(1.0, 2.0, 0.9, 10, tau, n, lo_w, hi_w)
        for blk in ("eta", "tau"):
            out[f"thm4.1 var_{blk}/upper"] = (_block_var(getattr(g0, blk)) / getattr(up, blk)).item()
            out[f"cor4.4 var_{blk}/upper"] = (_block_var(getattr(g_b, blk)) / getattr(cor, blk)).item()
    return out


@pytest.mark.statistical
@pytest.mark.parametrize("case", list(IW_CASES))
def test_thm_4_1_4_3_and_cor_4_4_hold_on_the_toy_task(gen, case):
    """Every side of Thms 4.1, 4.3 and Cor. 4.4 that is not vacuous for the case holds; the
    vacuous sides are so by theory (asserted), not skipped silently."""
    s = thm_4_x_stats(gen, case)
    if case == "wider":
        assert s["w_min"] == 0.0 and math.isfinite(s["w_max"])
    elif case == "narrower":
        assert s["w_min"] > 0 and s["w_max"] == math.inf
    else:
        assert 0.01 < s["w_min"] and s["w_max"] < 1.2, s  # both sides finite (w_min over 20 seeds: 0.17 ± 0.04)
    for k, v in s.items():
        if k.endswith("/upper"):
            assert v <= 1, (k, s)
        elif k.endswith("/lower"):
            assert v >= 1, (k, s)


def bounds_stats(gen_factory) -> dict[str, float]:
    """Every ratio above, for scripts/measure_thresholds.py."""
    out = dict(thm_3_1_3_5_stats(gen_factory()))
    for case in IW_CASES:
        out.update({f"{case} {k}": v for k, v in thm_4_x_stats(gen_factory(), case).items()})
    return out
