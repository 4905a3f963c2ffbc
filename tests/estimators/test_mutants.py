"""Tests written for mutants that survived the mutation run (docs/testing.md, "Mutation testing"):
each checks a property of the estimators' arithmetic, shapes or defaults that no other test
pinned down. The mutant each one kills is named in its docstring (mutmut's name)."""

from __future__ import annotations

import math

import pytest
import torch

from pgpe_rl.estimators import (
    hyper_log_prob,
    iw_pgpe_gradient,
    log_importance_weight_range,
    log_importance_weights,
    moving_average_baseline,
    pgpe_gradient,
    policy_log_prob,
    policy_score,
    self_normalize_log_weights,
    symmetric_coefficients,
    symmetric_pgpe_gradient,
    trajectory_log_weights,
)

D64 = torch.float64


def _symmetric(gen, batch=(3,), p=4, d=2):
    eta = torch.randn(*batch, d, generator=gen, dtype=D64)
    tau = 0.5 + torch.rand(*batch, d, generator=gen, dtype=D64)
    eps = tau.unsqueeze(-2) * torch.randn(*batch, p, d, generator=gen, dtype=D64)
    theta = torch.cat([eta.unsqueeze(-2) + eps, eta.unsqueeze(-2) - eps], -2)
    returns = 2.0 + torch.randn(*batch, 2 * p, generator=gen, dtype=D64)
    return theta, returns, eta, tau


def test_symmetric_defaults_are_no_baseline(gen):
    """pgpe.x_symmetric_coefficients__mutmut_1, x_symmetric_pgpe_gradient__mutmut_1 (default b = 1):
    without a baseline the τ-coefficient is the pair mean itself (§3.4.1)."""
    theta, r, eta, tau = _symmetric(gen)
    default, zero = symmetric_pgpe_gradient(theta, r, eta, tau), symmetric_pgpe_gradient(theta, r, eta, tau, 0.0)
    assert torch.equal(default.eta, zero.eta) and torch.equal(default.tau, zero.tau)
    rp, rm = r[..., :4], r[..., 4:]
    c_eta, c_tau = symmetric_coefficients(rp, rm)
    torch.testing.assert_close(c_tau.squeeze(-1), 0.5 * (rp + rm), rtol=0, atol=0)
    torch.testing.assert_close(c_eta.squeeze(-1), 0.5 * (rp - rm), rtol=0, atol=0)


def test_policy_score_shapes_without_trial_dims_and_with_several_actions(gen):
    """scores.x_policy_score__mutmut_6 (σ unsqueezed at dim 2 instead of −2): with *B = () and
    k = 2 actions the σ of each action must meet its own residual. Checked against autograd."""
    n, t, ell, k = 3, 4, 2, 2
    action = torch.randn(n, t, k, generator=gen, dtype=D64)
    features = torch.randn(n, t, ell, generator=gen, dtype=D64)
    mu = torch.randn(ell, k, generator=gen, dtype=D64, requires_grad=True)
    sigma = torch.tensor([0.5, 1.7], dtype=D64, requires_grad=True)
    s_mu, s_sigma = policy_score(action, features, mu.detach(), sigma.detach())
    assert s_mu.shape == (n, t, ell, k) and s_sigma.shape == (n, t, k)
    g_mu, g_sigma = torch.autograd.grad(policy_log_prob(action, features, mu, sigma).sum(), (mu, sigma))
    torch.testing.assert_close(s_mu.sum((0, 1)), g_mu, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(s_sigma.sum((0, 1)), g_sigma, rtol=1e-12, atol=1e-12)


def test_moving_average_accepts_xi_one_and_a_single_sample():
    """baselines.x_moving_average_baseline__mutmut_4 (ξ = 1 rejected), __mutmut_13 (N = 1
    rejected): ξ ∈ (0, 1] and N ≥ 1. With ξ = 1 each sample's baseline is the previous return."""
    r = torch.tensor([[1.0, 4.0, -2.0]], dtype=D64)
    b, nxt = moving_average_baseline(r, torch.tensor([0.5], dtype=D64), 1.0)
    assert b.tolist() == [[0.5, 1.0, 4.0]] and nxt.tolist() == [-2.0]
    b1, nxt1 = moving_average_baseline(r[:, :1], 0.5, 0.25)
    assert b1.tolist() == [[0.5]] and nxt1.tolist() == [0.5 + 0.25 * (1.0 - 0.5)]


def test_self_normalised_iw_pgpe_uses_the_normalised_weights(gen):
    """importance.x_iw_pgpe_gradient__mutmut_17 (self_normalize drops the weights): the estimate
    is IW-PGPE with w̃ = N w / Σ w, and differs from plain IW-PGPE."""
    eta, tau = torch.zeros(2, 3, dtype=D64), torch.ones(2, 3, dtype=D64)
    eta_p, tau_p = eta + 0.3, 1.4 * tau
    theta = eta_p.unsqueeze(-2) + tau_p.unsqueeze(-2) * torch.randn(2, 8, 3, generator=gen, dtype=D64)
    r = torch.randn(2, 8, generator=gen, dtype=D64)
    log_q = hyper_log_prob(theta, eta_p, tau_p)
    lw = log_importance_weights(theta, eta, tau, log_q)
    got = iw_pgpe_gradient(theta, r, eta, tau, log_q, self_normalize=True)
    want = pgpe_gradient(theta, r, eta, tau, log_weights=self_normalize_log_weights(lw))
    torch.testing.assert_close(got.eta, want.eta, rtol=1e-12, atol=0)
    torch.testing.assert_close(got.tau, want.tau, rtol=1e-12, atol=0)
    plain = iw_pgpe_gradient(theta, r, eta, tau, log_q)
    assert not torch.allclose(got.eta, plain.eta)


def test_weights_beyond_the_float_range_are_scaled_per_trial(gen):
    """baselines.x__scale_out__mutmut_5 and _7 (one scale over all trials): a trial whose weights
    are ~e^700 must not push another trial's weights (~e^-100) below the float range. Each trial of
    a batch equals the same trial estimated alone."""
    eta, tau = torch.zeros(2, 2, dtype=D64), torch.ones(2, 2, dtype=D64)
    theta = torch.randn(2, 6, 2, generator=gen, dtype=D64)
    r = torch.randn(2, 6, generator=gen, dtype=D64)
    lw = 0.1 * torch.randn(2, 6, generator=gen, dtype=D64) + torch.tensor([[700.0], [-100.0]], dtype=D64)
    r = r * torch.tensor([[1e-3], [1.0]], dtype=D64)  # trial 0's estimate stays finite (~e^700)
    both = pgpe_gradient(theta, r, eta, tau, log_weights=lw)
    for i in range(2):
        alone = pgpe_gradient(theta[i:i + 1], r[i:i + 1], eta[i:i + 1], tau[i:i + 1], log_weights=lw[i:i + 1])
        torch.testing.assert_close(both.eta[i:i + 1], alone.eta, rtol=1e-12, atol=0)
        torch.testing.assert_close(both.tau[i:i + 1], alone.tau, rtol=1e-12, atol=0)
    assert bool((both.eta[1] != 0).all()) and bool(torch.isfinite(both.eta).all())
    # and without trial dims (pgpe.x_pgpe_gradient__mutmut_45, _52: the scale squeezed at dim 2)
    single = pgpe_gradient(theta[0], r[0], eta[0], tau[0], log_weights=lw[0])
    torch.testing.assert_close(single.eta, both.eta[0], rtol=1e-12, atol=0)
    torch.testing.assert_close(single.tau, both.tau[0], rtol=1e-12, atol=0)


def test_weight_range_with_equal_means_and_a_wider_sampler():
    """importance.x_log_importance_weight_range__mutmut_27 (`same` as gap = 0 *or* equal means):
    η = η′ with τ′ > τ still has inf w = 0 (log −inf); only ρ = ρ′ gives the range {1}."""
    eta = torch.tensor([0.3, -1.0], dtype=D64)
    tau, tau_p = torch.tensor([0.5, 1.0], dtype=D64), torch.tensor([0.8, 1.0], dtype=D64)
    lo, hi = log_importance_weight_range(eta, tau, eta, tau_p)
    assert lo.item() == -math.inf
    assert hi.item() == pytest.approx(math.log(0.8 / 0.5), rel=1e-14)  # the second coordinate (ρ = ρ′) adds 0


def test_symmetric_split_rejects_non_mirrored_samples_of_small_magnitude():
    """pgpe.x_symmetric_split__mutmut_18 (scale − 1 instead of + 1: non-positive for small
    values, so no error): samples near 0 that are not mirror images are rejected, and the message
    names the layout and P."""
    eta = torch.zeros(1, 2, dtype=D64)
    theta = torch.tensor([[[0.01, 0.02], [0.03, -0.01], [0.01, 0.02], [0.03, -0.01]]], dtype=D64)  # θ⁻ = θ⁺
    with pytest.raises(ValueError, match=r"laid out as \[θ⁺₁…θ⁺_P, θ⁻₁…θ⁻_P\].*\(P = 2\)"):
        symmetric_pgpe_gradient(theta, torch.zeros(1, 4, dtype=D64), eta, torch.ones(1, 2, dtype=D64))


def test_moving_average_rejects_an_empty_batch_naming_its_shape():
    """baselines.x_moving_average_baseline__mutmut_7 (`and`: no error for N = 0), _14, _15 (the
    message loses the shape)."""
    with pytest.raises(ValueError, match=r"N ≥ 1; got \(3, 0\)"):
        moving_average_baseline(torch.zeros(3, 0, dtype=D64), None, 0.1)


def test_moving_average_keeps_a_python_float_initial_state_in_the_returns_dtype():
    """baselines.x_moving_average_baseline__mutmut_30, _33 (the state built in the default dtype):
    b(1) = 0.1 exactly in float64, not float32's 0.10000000149."""
    b, _ = moving_average_baseline(torch.ones(2, 3, dtype=D64), 0.1, 0.5)
    assert b.dtype == D64 and b[0, 0].item() == 0.1


def _h2(gamma, t):
    return ((1 - gamma**t) / (1 - gamma)) ** 2


def test_every_bound_against_its_formula_at_generic_values():
    """bounds.x_reinforce_variance_bounds__mutmut_13, _15, _18 and their kin: the hand-computed
    test uses α = 1, β = 2, at which α² = α³ = 1/α² and β² = 2β; here every argument is generic,
    and each theorem is written out from the thesis again."""
    from pgpe_rl.estimators import (
        iw_pgpe_ob_reduction_bounds,
        iw_pgpe_ob_variance_upper_bounds,
        iw_pgpe_variance_upper_bounds,
        ob_variance_upper_bounds,
        pgpe_ob_reduction_bounds,
        pgpe_variance_upper_bounds,
        reinforce_ob_reduction_bounds,
        reinforce_variance_bounds,
    )
    from pgpe_rl.estimators.bounds import excess_variance, expected_sq_score_norm, inverse_variance_trace

    a, b, g, t, n, s, c, d, w_lo, w_hi = 0.7, 1.9, 0.8, 7, 13, 0.45, 2.5, 6.5, 0.3, 2.2
    tau = torch.tensor([0.6, 1.3], dtype=D64)
    big_b = 0.6**-2 + 1.3**-2
    h2 = _h2(g, t)
    approx = lambda x: pytest.approx(x, rel=1e-12)  # noqa: E731
    assert inverse_variance_trace(tau).item() == approx(big_b)
    assert expected_sq_score_norm(tau).item() == approx(3 * big_b)
    assert excess_variance(1.5, -0.5, 4.0, 8) == approx(2.0)
    up = pgpe_variance_upper_bounds(b, g, t, tau, n)  # Thm 3.1
    assert (up.eta.item(), up.tau.item()) == (approx(b**2 * h2 * big_b / n), approx(2 * b**2 * h2 * big_b / n))
    rb = reinforce_variance_bounds(a, b, g, t, s, n, c, d)  # Thm 3.2
    k = h2 / (n * s**2)
    assert rb.mu_lower.item() == approx(k * (c * a**2 - d * b**2 / (2 * math.pi)))
    assert rb.mu_upper.item() == approx(k * d * b**2) and rb.sigma_upper.item() == approx(k * 2 * t * b**2)
    lo, hi = pgpe_ob_reduction_bounds(a, b, g, t, tau, n)  # Thm 3.5
    assert (lo.item(), hi.item()) == (approx(a**2 * h2 * big_b / n), approx(b**2 * h2 * big_b / n))
    lo, hi = reinforce_ob_reduction_bounds(a, b, g, t, s, n, c, d)  # Thm 3.6
    assert (lo.item(), hi.item()) == (approx(k * c * a**2), approx(k * d * b**2))
    ob = ob_variance_upper_bounds(a, b, g, t, tau, s, n, c, d)  # Thm 3.7
    assert ob.pgpe.item() == approx(h2 * (b**2 - a**2) * big_b / n)
    assert ob.reinforce.item() == approx(h2 * (b**2 * d - a**2 * c) / (n * s**2))
    iw = iw_pgpe_variance_upper_bounds(b, g, t, tau, n, w_hi)  # Thm 4.1
    assert (iw.eta.item(), iw.tau.item()) == (approx(b**2 * h2 * big_b * w_hi / n), approx(2 * b**2 * h2 * big_b * w_hi / n))
    red = iw_pgpe_ob_reduction_bounds(a, b, g, t, tau, n, w_lo, w_hi)  # Thm 4.3
    assert red.lower.eta.item() == approx(a**2 * h2 * big_b * w_lo / n) and red.lower.tau.item() == approx(2 * red.lower.eta.item())
    assert red.upper.eta.item() == approx(b**2 * h2 * big_b * w_hi / n) and red.upper.tau.item() == approx(2 * red.upper.eta.item())
    cor = iw_pgpe_ob_variance_upper_bounds(a, b, g, t, tau, n, w_lo, w_hi)  # Cor. 4.4
    assert cor.eta.item() == approx(h2 * big_b * (b**2 * w_hi - a**2 * w_lo) / n) and cor.tau.item() == approx(2 * cor.eta.item())
    assert pgpe_variance_upper_bounds(b, 1.0, t, tau, n).eta.item() == approx(b**2 * t**2 * big_b / n)  # γ = 1


def test_rho_gradient_norm_over_the_last_dim_for_any_trial_dims(gen):
    """pgpe.xǁRhoGradientǁnorm__mutmut_4, _7 (sum over dim 1): ‖∇ρĴ‖ per trial for *B = () and
    *B = (2, 3)."""
    from pgpe_rl.estimators import RhoGradient

    for batch in ((), (2, 3)):
        e, t = torch.randn(*batch, 4, generator=gen, dtype=D64), torch.randn(*batch, 4, generator=gen, dtype=D64)
        want = torch.cat([e, t], -1).norm(dim=-1)
        torch.testing.assert_close(RhoGradient(e, t).norm(), want, rtol=1e-14, atol=0)


def test_per_coordinate_and_blockwise_baselines_check_the_log_weights(gen):
    """pgpe.x_pgpe_optimal_baseline__mutmut_6, _11, per_coordinate _6, _11 and blockwise _6, _11
    (the log-weights not validated): a log_weights of the wrong shape is a clear error naming it."""
    from pgpe_rl.estimators import (
        pgpe_optimal_baseline,
        pgpe_optimal_baseline_blockwise,
        pgpe_optimal_baseline_per_coordinate,
    )

    theta = torch.randn(2, 5, 3, generator=gen, dtype=D64)
    r, eta, tau = torch.randn(2, 5, generator=gen, dtype=D64), torch.zeros(2, 3, dtype=D64), torch.ones(2, 3, dtype=D64)
    for fn in (pgpe_optimal_baseline, pgpe_optimal_baseline_per_coordinate, pgpe_optimal_baseline_blockwise):
        with pytest.raises(ValueError, match="log_weights"):
            fn(theta, r, eta, tau, torch.zeros(2, 4, dtype=D64))


def test_leave_one_out_with_two_samples_is_the_other_sample():
    """baselines.x_leave_one_out_weighted_mean_log_space__mutmut_12 (top-3 of 2 logits)."""
    from pgpe_rl.estimators import leave_one_out_weighted_mean_log_space

    out = leave_one_out_weighted_mean_log_space(torch.tensor([[1.0, 5.0]], dtype=D64), torch.tensor([[0.3, -2.0]], dtype=D64))
    assert out.tolist() == [[5.0, 1.0]]


def test_a_scaled_coefficient_of_exactly_one_is_scaled_back():
    """baselines.x_unscale__mutmut_9 (an x of exactly 1 left unscaled): one sample, log w = 200
    (the scaled path), score 1 and return 1 give ∇η Ĵ = e^200 exactly as in linear space."""
    theta, r = torch.ones(1, 1, 1, dtype=D64), torch.ones(1, 1, dtype=D64)
    eta, tau = torch.zeros(1, 1, dtype=D64), torch.ones(1, 1, dtype=D64)
    g = pgpe_gradient(theta, r, eta, tau, log_weights=torch.full((1, 1), 200.0, dtype=D64))
    assert g.eta.item() == pytest.approx(math.exp(200.0), rel=1e-14)


def test_a_tiny_coefficient_on_a_scale_beyond_the_float_range_stays_finite():
    """unscale formed exp(log_scale) first, which overflows for log w > 709 (float64) even where
    exp(log w) · x is finite: one sample, log w = 720 and return 10⁻³⁰⁰ give ∇η Ĵ = e⁷²⁰ · 10⁻³⁰⁰
    ≈ 10¹³ (it was inf), in the function and in the loss module."""
    from tensordict import TensorDict

    from pgpe_rl.distributions import GaussianHyperPolicy
    from pgpe_rl.estimators.baselines import unscale
    from pgpe_rl.objectives import PGPELoss

    expected = math.exp(720.0 + math.log(1e-300))
    x = torch.tensor([1e-300, -1e-300, 0.0, 2.0], dtype=D64)
    out = unscale(x, torch.tensor(720.0, dtype=D64))
    assert out[:2].tolist() == pytest.approx([expected, -expected], rel=1e-12)
    assert out[2].item() == 0.0 and out[3].item() == math.inf
    assert unscale(torch.tensor([1e300], dtype=D64), torch.tensor(-720.0, dtype=D64)).item() == pytest.approx(
        math.exp(math.log(1e300) - 720.0), rel=1e-12
    )
    theta, r = torch.ones(1, 1, 1, dtype=D64), torch.full((1, 1), 1e-300, dtype=D64)
    eta, tau = torch.zeros(1, 1, dtype=D64), torch.ones(1, 1, dtype=D64)
    g = pgpe_gradient(theta, r, eta, tau, log_weights=torch.full((1, 1), 720.0, dtype=D64))
    assert g.eta.item() == pytest.approx(expected, rel=1e-12)
    hp = GaussianHyperPolicy(eta.clone(), tau.clone())
    loss = PGPELoss(hp, baseline="none", weighting="importance")
    log_q = torch.full((1, 1), -720.0, dtype=D64) + hyper_log_prob(theta, eta, tau)
    loss(TensorDict({"theta": theta, "return": r, "sample_log_prob": log_q}, batch_size=[1, 1]))["loss_pgpe"].backward()
    assert (-hp.eta.grad).item() == pytest.approx(expected, rel=1e-10)


def test_advantage_coefficients_default_and_large_weights(gen):
    """baselines.x_advantage_coefficients__mutmut_1 (default b = 1), _10, _14 (a block left in
    the scaled units): c = w (R − b) exactly, also with weights beyond e^177 (the scaled path)."""
    from pgpe_rl.estimators import advantage_coefficients

    r = torch.randn(2, 4, generator=gen, dtype=D64)
    c_eta, c_tau = advantage_coefficients(r)
    assert torch.equal(c_eta[..., 0], r) and torch.equal(c_tau[..., 0], r)
    lw = torch.full((2, 4), 200.0, dtype=D64) + 0.01 * torch.randn(2, 4, generator=gen, dtype=D64)
    c_eta, c_tau = advantage_coefficients(r, (0.5, -0.5), lw)
    torch.testing.assert_close(c_eta[..., 0], lw.exp() * (r - 0.5), rtol=1e-13, atol=0)
    torch.testing.assert_close(c_tau[..., 0], lw.exp() * (r + 0.5), rtol=1e-13, atol=0)


def test_weight_range_with_equal_widths_and_batched_trials():
    """importance.x_log_importance_weight_range__mutmut_39, _56 (τ = τ′ treated as τ < τ′ or
    τ > τ′), _65, _68 (summed over the trial dims too): τ = τ′ with η ≠ η′ is unbounded both
    ways; each trial gets its own range."""
    eta = torch.tensor([[0.0], [0.0]], dtype=D64)
    tau = torch.tensor([[1.0], [0.5]], dtype=D64)
    eta_p, tau_p = torch.tensor([[0.5], [0.0]], dtype=D64), torch.tensor([[1.0], [1.0]], dtype=D64)
    lo, hi = log_importance_weight_range(eta, tau, eta_p, tau_p)
    assert lo.shape == hi.shape == (2,)
    assert lo[0].item() == -math.inf and hi[0].item() == math.inf
    assert lo[1].item() == -math.inf and hi[1].item() == pytest.approx(math.log(2.0), rel=1e-14)


def test_policy_mean_one_feature_one_action_without_trial_dims(gen):
    """scores.x_policy_mean__mutmut_8 (mu unsqueezed at dim 3): the ℓ = k = 1 fast path with
    *B = () is Mᵀφ(s)."""
    from pgpe_rl.estimators import policy_mean

    features = torch.randn(3, 4, 1, generator=gen, dtype=D64)
    mu = torch.tensor([[0.7]], dtype=D64)
    assert torch.equal(policy_mean(features, mu), features * 0.7)


def test_truncation_mask_is_boolean_and_caps_below_one_are_allowed(gen):
    """importance.x_truncate_log_weights__mutmut_5, _7 (the no-truncation mask not boolean), _10
    (c ≤ 1 rejected): c = 0.5 caps every weight at 0.5."""
    from pgpe_rl.estimators import truncate_log_weights

    lw = torch.randn(2, 6, generator=gen, dtype=D64)
    same, mask = truncate_log_weights(lw, None)
    assert same is lw and mask.dtype == torch.bool and not mask.any()
    capped, mask = truncate_log_weights(lw, 0.5)
    assert mask.dtype == torch.bool and torch.equal(mask, lw > math.log(0.5))
    assert torch.equal(capped, lw.clamp(max=math.log(0.5)))
    # a weight exactly at the cap is not counted as truncated (importance.x_truncate_log_weights__mutmut_15)
    _, mask = truncate_log_weights(torch.tensor([math.log(2.0), 0.0], dtype=D64), 2.0)
    assert mask.tolist() == [False, False]


def test_products_beyond_the_float_range_cancel_in_the_scaled_path():
    """baselines.x__may_overflow__mutmut_4 (the scaled path only from log w > 887): with w = e^700
    each w·R·f overflows (±inf, and their mean NaN), but the two samples' contributions cancel:
    the estimate is exactly 0."""
    theta = torch.tensor([[[1.0], [-1.0]]], dtype=D64)
    r = torch.full((1, 2), 1e10, dtype=D64)
    g = pgpe_gradient(theta, r, torch.zeros(1, 1, dtype=D64), torch.ones(1, 1, dtype=D64),
                      log_weights=torch.full((1, 2), 700.0, dtype=D64))
    assert g.eta.tolist() == [[0.0]] and g.tau.tolist() == [[0.0]]


def test_symmetric_split_tolerance_is_relative_to_the_sample_scale():
    """pgpe.x_symmetric_split__mutmut_19, _20, _24 (the scale of the mirror check changed): a pair
    off by 80 eps of its scale |θ⁺| + |θ⁻| + |η| + 1 is rejected, one off by 40 eps accepted."""
    eps = torch.finfo(D64).eps
    tau, r = torch.ones(1, 1, dtype=D64), torch.zeros(1, 2, dtype=D64)
    eta = torch.zeros(1, 1, dtype=D64)  # scale 0.5 + 0.5 + 0 + 1 = 2
    bad = torch.tensor([[[0.5], [-0.5 + 80 * eps * 2]]], dtype=D64)
    with pytest.raises(ValueError, match="mirror images"):
        symmetric_pgpe_gradient(bad, r, eta, tau)
    eta = torch.full((1, 1), 10.0, dtype=D64)  # scale 11 + 9 + 10 + 1 = 31
    ok = torch.tensor([[[11.0], [9.0 + 40 * eps * 31]]], dtype=D64)
    symmetric_pgpe_gradient(ok, r, eta, tau)


def test_a_wrong_baseline_shape_names_the_baseline_or_its_block(gen):
    """baselines.x__expand__mutmut_18–22, x__advantages__mutmut_9, _14, _19, _24 (the message
    says "block" for the wrong form): one baseline and a (b_η, b_τ) pair are named as such."""
    from pgpe_rl.estimators import advantage_coefficients

    r, bad = torch.randn(2, 5, generator=gen, dtype=D64), torch.zeros(2, 1, 1, 1, dtype=D64)
    with pytest.raises(ValueError, match=r"^a baseline must be a float or have shape \[\*B\]"):
        advantage_coefficients(r, bad)
    with pytest.raises(ValueError, match=r"^a baseline block must be a float or have shape \[\*B\]"):
        advantage_coefficients(r, (0.0, bad))


def test_weighted_mean_falls_back_per_trial():
    """baselines.x_weighted_mean_log_space__mutmut_2, _4 ("every logit −inf" decided over all
    trials): a trial whose weights are all zero gets the plain mean while the others keep theirs."""
    from pgpe_rl.estimators import weighted_mean_log_space

    v = torch.tensor([[1.0, 3.0], [1.0, 3.0]], dtype=D64)
    logits = torch.tensor([[-math.inf, -math.inf], [0.0, math.log(3.0)]], dtype=D64)
    assert weighted_mean_log_space(v, logits).tolist() == [2.0, 2.5]


def test_optimal_constant_baseline_defaults_and_its_zero_denominator_fallback():
    """baselines.x_optimal_constant_baseline__mutmut_1 (leave-one-out by default), _14, _17, _19,
    _21, _22 (the fallback for Σ w² q = 0 not the w²-weighted mean), and
    x_scaled_advantage_coefficients__mutmut_1 (default b = 1)."""
    from pgpe_rl.estimators import optimal_constant_baseline
    from pgpe_rl.estimators.baselines import scaled_advantage_coefficients

    r = torch.tensor([[1.0, 6.0]], dtype=D64)
    q = torch.tensor([[2.0, 3.0]], dtype=D64)
    assert optimal_constant_baseline(r, q).shape == (1,)
    # every θ at η (q = 0): the documented fallback is Σ w² R / Σ w², here (1·1 + 4·6)/5
    out = optimal_constant_baseline(r, torch.zeros_like(q), torch.tensor([[0.0, math.log(2.0)]], dtype=D64))
    assert out.item() == pytest.approx(5.0, rel=1e-14)
    c_eta, c_tau, s_eta, s_tau = scaled_advantage_coefficients(r)
    assert torch.equal(c_eta[..., 0], r) and torch.equal(c_tau[..., 0], r) and s_eta is None and s_tau is None


def test_rwr_return_weights_per_trial_and_their_checks():
    """rwr.x_rwr_return_log_weights__mutmut_4, _10–_13, _17, _18, _31–_33 (checks and messages),
    _36, _38, _39, _51 (the exp transform's range not per trial, or spans below 1 not divided by),
    _60, _64, _67, _69, _70 (transform 'none': zero returns rejected; the reference's dtype and
    shape)."""
    from pgpe_rl.estimators import rwr_return_log_weights

    r = torch.tensor([[[0.0, 0.2, 0.5], [1.0, 4.0, 2.0]], [[-3.0, -1.0, -2.0], [0.3, 0.1, 0.2]]], dtype=D64)
    log_u, ref = rwr_return_log_weights(r, "exp", 2.0)
    hi, lo = r.amax(-1, keepdim=True), r.amin(-1, keepdim=True)
    torch.testing.assert_close(log_u, 2.0 * (r - hi) / (hi - lo), rtol=1e-14, atol=0)
    assert torch.equal(ref, hi[..., 0])
    rwr_return_log_weights(r, "exp", 0.5)  # any β > 0
    with pytest.raises(ValueError, match=r"beta must be > 0; got 0\.0"):
        rwr_return_log_weights(r, "exp", 0.0)
    pos = r.abs()  # with zeros: allowed without a transform
    log_u, ref = rwr_return_log_weights(pos, "none")
    assert torch.equal(log_u, pos.log()) and ref.dtype == D64 and ref.shape == (2, 2) and not ref.any()
    assert rwr_return_log_weights(torch.tensor([[2.5]], dtype=D64), "shift")[1].tolist() == [2.5]  # N = 1
    with pytest.raises(ValueError, match=r"N ≥ 1; got \(2, 0\)"):
        rwr_return_log_weights(torch.zeros(2, 0, dtype=D64))
    with pytest.raises(ValueError, match=r"^returns contains a non-finite value"):
        rwr_return_log_weights(torch.tensor([1.0, math.nan], dtype=D64))


def test_centered_ranks_of_one_two_and_unbatched_samples():
    """shaping.x_centered_ranks__mutmut_2 (n from dim 1), _5, _6 (N = 2 treated as N = 1)."""
    from pgpe_rl.estimators import centered_ranks

    assert centered_ranks(torch.tensor([3.0, 1.0])).tolist() == [0.5, -0.5]
    assert centered_ranks(torch.tensor([[3.0, 1.0, 2.0]])).tolist() == [[0.5, -0.5, 0.0]]
    assert centered_ranks(torch.tensor([[7.0]])).tolist() == [[0.0]]


def test_rwr_update_with_one_record_and_its_empty_error(gen):
    """rwr.x_rwr_update__mutmut_17 (N = 1 rejected), _18–_21 (the message)."""
    from pgpe_rl.estimators import rwr_update

    features = torch.randn(1, 5, 2, generator=gen, dtype=D64)
    action = torch.randn(1, 5, 1, generator=gen, dtype=D64)
    mu, sigma = rwr_update(features, action, torch.zeros(1, dtype=D64))
    assert bool(torch.isfinite(mu).all()) and bool(torch.isfinite(sigma).all())
    with pytest.raises(ValueError, match=r"^no records \(N = 0\)$"):
        rwr_update(features[:0], action[:0], torch.zeros(0, dtype=D64))


def test_reinforce_defaults_norm_and_checks(gen):
    """reinforce.xǁPolicyGradientǁnorm__mutmut_9 (σ summed over dim 1), x_reinforce_gradient__mutmut_1
    (default b = 1), _7, _12 (returns not validated), _14, _22, _23, _28, _29 and
    x_trajectory_log_weights__mutmut_10, _18, _19, _22, _26, _27 (messages that lose the field)."""
    from pgpe_rl.estimators import PolicyGradient, reinforce_gradient

    g = PolicyGradient(torch.tensor([[3.0]], dtype=D64), torch.tensor([4.0], dtype=D64))  # *B = ()
    assert g.norm().item() == 5.0
    action = torch.randn(2, 5, 3, 1, generator=gen, dtype=D64)
    features = torch.randn(2, 5, 3, 1, generator=gen, dtype=D64)
    mu, sigma = torch.zeros(2, 1, 1, dtype=D64), torch.ones(2, 1, dtype=D64)
    r = torch.randn(2, 5, generator=gen, dtype=D64)
    default, zero = reinforce_gradient(action, features, mu, sigma, r), reinforce_gradient(action, features, mu, sigma, r, 0.0)
    assert torch.equal(default.mu, zero.mu) and torch.equal(default.sigma, zero.sigma)
    with pytest.raises(ValueError, match="returns"):
        reinforce_gradient(action, features, mu, sigma, r[:, :4])
    with pytest.raises(ValueError, match=r"^log_weights"):
        reinforce_gradient(action, features, mu, sigma, r, log_weights=torch.zeros(2, 4, dtype=D64))
    with pytest.raises(ValueError, match=r"a REINFORCE baseline must be a float, \[\*B\] or \[\*B, N\]; got \(2, 5, 1\)"):
        reinforce_gradient(action, features, mu, sigma, r, torch.zeros(2, 5, 1, dtype=D64))
    with pytest.raises(ValueError, match=r"^sample_log_prob"):
        trajectory_log_weights(action, features, mu, sigma, torch.zeros(2, 4, dtype=D64))
    with pytest.raises(ValueError, match=r"^sample_log_prob"):
        trajectory_log_weights(action, features, mu, sigma, torch.full((2, 5), math.nan, dtype=D64))
