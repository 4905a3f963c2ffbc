"""Baselines: the moving average (§3.3.1) and the log-space weighted means behind b* (Thm 3.4)."""

from __future__ import annotations

import math

import pytest
import torch

from pgpe_rl.estimators import (
    advantage_coefficients,
    leave_one_out_weighted_mean_log_space,
    moving_average_baseline,
    weighted_mean_log_space,
)

D64 = torch.float64


def test_moving_average_matches_naive_recursion(gen):
    r = torch.randn(3, 9, generator=gen, dtype=D64)
    b0 = torch.randn(3, generator=gen, dtype=D64)
    xi = 0.3
    b, nxt = moving_average_baseline(r, b0, xi)
    for m in range(3):
        state = b0[m].item()
        for n in range(9):
            assert b[m, n].item() == pytest.approx(state, abs=1e-13)
            state = xi * r[m, n].item() + (1 - xi) * state  # the thesis' form
        assert nxt[m].item() == pytest.approx(state, abs=1e-13)


def test_moving_average_baseline_of_sample_n_ignores_sample_n(gen):
    r = torch.randn(8, generator=gen, dtype=D64)
    b, _ = moving_average_baseline(r, 0.5, 0.2)
    r2 = r.clone()
    r2[4] += 100.0
    b2, _ = moving_average_baseline(r2, 0.5, 0.2)
    assert torch.equal(b[:5], b2[:5]) and not torch.equal(b[5:], b2[5:])


def test_moving_average_initial_none_is_zero_and_equal_returns_stay_exact():
    r = torch.full((2, 5), 0.1 + 0.2, dtype=torch.float32)
    b, _ = moving_average_baseline(r, None, 0.37)
    assert torch.equal(b[:, 0], torch.zeros(2))
    # once the state equals the common return, b stays exactly equal to it
    b, nxt = moving_average_baseline(r, r[:, 0], 0.37)
    assert torch.equal(b, r) and torch.equal(nxt, r[:, 0])
    c_eta, c_tau = advantage_coefficients(r, b)
    assert torch.equal(c_eta, torch.zeros_like(c_eta)) and torch.equal(c_tau, torch.zeros_like(c_tau))


@pytest.mark.parametrize("xi", [0.0, -0.1, 1.5])
def test_moving_average_rejects_bad_xi(xi):
    with pytest.raises(ValueError, match="xi"):
        moving_average_baseline(torch.zeros(3), None, xi)


def test_weighted_mean_log_space_matches_linear_space(gen):
    v = torch.randn(4, 6, generator=gen, dtype=D64)
    logits = torch.randn(4, 6, generator=gen, dtype=D64)
    w = logits.exp()
    ref = (w * v).sum(-1) / w.sum(-1)
    torch.testing.assert_close(weighted_mean_log_space(v, logits), ref, rtol=0, atol=1e-13)


def test_weighted_mean_survives_logits_that_underflow_in_linear_space():
    v = torch.tensor([1.0, 2.0, 4.0])
    logits = torch.tensor([-2000.0, -2001.0, -5000.0])  # exp() is exactly 0 in float32
    out = weighted_mean_log_space(v, logits)
    e = math.exp(-1.0)
    assert out.item() == pytest.approx((1 + 2 * e) / (1 + e), rel=1e-6)


def test_weighted_mean_fallbacks_are_documented_and_finite():
    v = torch.tensor([[1.0, 3.0], [1.0, 3.0]])
    dead = torch.full((2, 2), -math.inf)
    # no fallback logits: plain mean
    assert torch.equal(weighted_mean_log_space(v, dead), torch.tensor([2.0, 2.0]))
    # fallback logits (2 log w): w²-weighted mean
    fb = torch.tensor([[0.0, math.log(3.0)], [-math.inf, -math.inf]])
    out = weighted_mean_log_space(v, dead, fb)
    assert out[0].item() == pytest.approx((1 + 3 * 3) / 4) and out[1].item() == 2.0


def test_weighted_mean_of_equal_values_is_exact(gen):
    v = torch.full((3, 7), 0.7, dtype=torch.float32)
    logits = torch.randn(3, 7, generator=gen) * 30
    assert torch.equal(weighted_mean_log_space(v, logits), v[:, 0])


def _naive_loo(v, logits):
    n = v.shape[-1]
    out = torch.empty_like(v)
    for i in range(n):
        keep = [j for j in range(n) if j != i]
        out[..., i] = weighted_mean_log_space(v[..., keep], logits[..., keep])
    return out


def test_leave_one_out_matches_naive(gen):
    v = torch.randn(5, 8, generator=gen, dtype=D64)
    logits = 5 * torch.randn(5, 8, generator=gen, dtype=D64)
    torch.testing.assert_close(leave_one_out_weighted_mean_log_space(v, logits), _naive_loo(v, logits), rtol=0, atol=1e-12)


def test_leave_one_out_with_a_dominant_sample_and_dead_logits():
    v = torch.tensor([[1.0, 2.0, 3.0, 4.0]], dtype=D64)
    logits = torch.tensor([[0.0, 900.0, -1.0, -math.inf]], dtype=D64)  # exp(900) overflows
    out = leave_one_out_weighted_mean_log_space(v, logits)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, _naive_loo(v, logits), rtol=0, atol=1e-12)
    # only one other finite logit (or none): its value, then the plain mean
    v2 = torch.tensor([[5.0, 7.0, 9.0]], dtype=D64)
    l2 = torch.tensor([[0.0, -math.inf, -math.inf]], dtype=D64)
    out2 = leave_one_out_weighted_mean_log_space(v2, l2)
    assert out2.tolist() == [[8.0, 5.0, 5.0]]


def test_leave_one_out_single_sample_is_zero():
    assert leave_one_out_weighted_mean_log_space(torch.tensor([3.0]), torch.tensor([0.0])).item() == 0.0


def test_advantage_coefficients_baseline_forms(gen):
    r = torch.randn(2, 5, generator=gen, dtype=D64)
    lw = torch.randn(2, 5, generator=gen, dtype=D64)
    b_trial = torch.randn(2, generator=gen, dtype=D64)
    b_sample = torch.randn(2, 5, generator=gen, dtype=D64)
    b_coord = torch.randn(2, 1, 3, generator=gen, dtype=D64)
    c, _ = advantage_coefficients(r, b_trial, lw)
    torch.testing.assert_close(c[..., 0], lw.exp() * (r - b_trial[:, None]))
    c, _ = advantage_coefficients(r, b_sample)
    torch.testing.assert_close(c[..., 0], r - b_sample)
    c_eta, c_tau = advantage_coefficients(r, (b_coord, 0.5))
    torch.testing.assert_close(c_eta, r[..., None] - b_coord)
    torch.testing.assert_close(c_tau[..., 0], r - 0.5)
    with pytest.raises(ValueError, match=r"baseline.*\[\*B\], \[\*B, N\]"):
        advantage_coefficients(r, torch.zeros(2, 1, 1, 1))
