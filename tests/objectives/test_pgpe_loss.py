"""PGPELoss: −∇ρ loss equals the closed-form estimator for every option combination."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from tensordict import TensorDict

from pgpe_rl.distributions import GaussianHyperPolicy
from pgpe_rl.estimators import (
    advantage_coefficients,
    effective_sample_size,
    hyper_log_prob,
    hyper_log_prob_terms,
    log_importance_weights,
    moving_average_baseline,
    pgpe_gradient,
    pgpe_optimal_baseline,
    pgpe_optimal_baseline_blockwise,
    pgpe_optimal_baseline_per_coordinate,
    self_normalize_log_weights,
    symmetric_coefficients,
    symmetric_optimal_baseline,
    symmetric_pgpe_gradient,
    truncate_log_weights,
)
from pgpe_rl.objectives import PGPELoss
from pgpe_rl.optim import NormalizedGradientAscent

# every case under both forms of the fused kernel (the whole-records and chunked passes in torch
# ops and compiled): the loss module's outputs come from whichever runs
pytestmark = pytest.mark.usefixtures("fused_backend")

D64 = torch.float64
B, P, D, ITERS = (2,), 3, 4, 3


def _records(gen, hp: GaussianHyperPolicy, dtype=D64) -> TensorDict:
    """ITERS iterations of 2P records per trial; the newest drawn symmetrically from the current ρ,
    the older ones from other ρ′ (so that importance weights differ from 1)."""
    eta, tau = hp.eta.detach(), hp.tau.detach()
    parts = []
    for it in range(ITERS):
        if it == ITERS - 1:
            e, t = eta, tau
        else:
            e = eta + 0.3 * torch.randn(eta.shape, generator=gen, dtype=dtype)
            t = tau * (0.8 + 0.4 * torch.rand(tau.shape, generator=gen, dtype=dtype))
        eps = t.unsqueeze(-2) * torch.randn(*B, P, D, generator=gen, dtype=dtype)
        theta = torch.cat([e.unsqueeze(-2) + eps, e.unsqueeze(-2) - eps], -2)
        parts.append(
            TensorDict(
                {
                    "theta": theta,
                    "return": -(theta - 0.5).square().sum(-1) + 0.1 * torch.randn(*B, 2 * P, generator=gen, dtype=dtype),
                    "sample_log_prob": hyper_log_prob(theta, e, t),
                    "iteration": torch.full((*B, 2 * P), it),
                },
                batch_size=[*B, 2 * P],
            )
        )
    return torch.cat(parts, -1)


def _hp(gen, dtype=D64):
    return GaussianHyperPolicy(torch.randn(*B, D, generator=gen, dtype=dtype), 0.5 + torch.rand(*B, D, generator=gen, dtype=dtype))


def _valid(baseline, symmetric, weighting, truncation, self_normalize, loo):
    if baseline == "moving" and weighting != "none":
        return False
    if (truncation is not None or self_normalize) and weighting != "importance":
        return False
    if loo and baseline not in ("optimal", "optimal_per_coordinate"):
        return False
    return True


COMBOS = [
    c
    for c in itertools.product(
        ["none", "moving", "optimal", "optimal_per_coordinate"], [False, True], ["none", "naive", "importance"], [None, 2.0], [False, True], [False, True]
    )
    if _valid(*c)
]


def _expected(td, eta, tau, baseline, symmetric, weighting, truncation, self_normalize, loo, xi=0.1):
    """The estimator assembled directly from the pure functions."""
    if weighting == "none":
        td = td[..., td["iteration"][0] == ITERS - 1]
    theta, r = td["theta"], td["return"]
    if symmetric and weighting == "none":
        p = theta.shape[-2] // 2
        if baseline == "none":
            b = 0.0
        elif baseline == "moving":
            b, _ = moving_average_baseline(0.5 * (r[..., :p] + r[..., p:]), None, xi)
        else:
            b = symmetric_optimal_baseline(theta, r, eta, tau, per_coordinate=baseline == "optimal_per_coordinate", leave_one_out=loo)
        return symmetric_pgpe_gradient(theta, r, eta, tau, b), None
    lw = None
    if weighting == "importance":
        lw, _ = truncate_log_weights(log_importance_weights(theta, eta, tau, td["sample_log_prob"]), truncation)
        if self_normalize:
            lw = self_normalize_log_weights(lw)
    if baseline == "none":
        b = 0.0
    elif baseline == "moving":
        b, _ = moving_average_baseline(r, None, xi)
    elif baseline == "optimal_per_coordinate":
        b = pgpe_optimal_baseline_per_coordinate(theta, r, eta, tau, lw, loo)
    elif symmetric:
        b = pgpe_optimal_baseline_blockwise(theta, r, eta, tau, lw, loo)
    else:
        b = pgpe_optimal_baseline(theta, r, eta, tau, lw, loo)
    return pgpe_gradient(theta, r, eta, tau, b, lw), lw


@pytest.mark.parametrize("baseline,symmetric,weighting,truncation,self_normalize,loo", COMBOS)
def test_minus_gradient_of_loss_is_the_estimator(gen, baseline, symmetric, weighting, truncation, self_normalize, loo):
    hp = _hp(gen)
    td = _records(gen, hp)
    loss = PGPELoss(
        hp, baseline=baseline, symmetric=symmetric, weighting=weighting, truncation=truncation, self_normalize=self_normalize, leave_one_out=loo
    )
    out = loss(td)
    out["loss_pgpe"].backward()
    eta, tau = hp.eta.detach(), hp.tau.detach()
    g, lw = _expected(td, eta, tau, baseline, symmetric, weighting, truncation, self_normalize, loo)
    torch.testing.assert_close(-hp.eta.grad, g.eta, rtol=0, atol=1e-10)
    torch.testing.assert_close(-hp.tau.grad, g.tau, rtol=0, atol=1e-10)
    torch.testing.assert_close(out["grad_norm"], g.norm(), rtol=0, atol=1e-10)
    n_expected = 2 * P * (1 if weighting == "none" else ITERS) // (2 if symmetric and weighting == "none" else 1)
    assert out["n_records"].item() == n_expected
    if lw is not None:
        torch.testing.assert_close(out["ess"], effective_sample_size(lw), rtol=0, atol=1e-10)
        torch.testing.assert_close(out["max_log_weight"], lw.amax(-1), rtol=0, atol=1e-12)
    assert torch.isfinite(out["baseline"]).all() and out["baseline"].shape == B


@pytest.mark.parametrize("weighting", ["none", "importance"])
def test_a_scaled_loss_scales_both_gradients(gen, weighting):
    """A caller's weighted sum of losses (3·loss here) takes 3× the gradient of η and of τ: the
    surrogate's backward multiplies the estimate by the incoming gradient, whatever its value."""
    hp = _hp(gen)
    td = _records(gen, hp)
    grads = []
    for scale in (1.0, 3.0):
        hp.eta.grad = hp.tau.grad = None
        (scale * PGPELoss(hp, baseline="optimal", weighting=weighting)(td)["loss_pgpe"]).backward()
        grads.append((hp.eta.grad.clone(), hp.tau.grad.clone()))
    (e1, t1), (e3, t3) = grads
    assert bool((t1 != 0).all()) and bool((e1 != 0).all())
    torch.testing.assert_close(e3, 3.0 * e1, rtol=1e-14, atol=0)
    torch.testing.assert_close(t3, 3.0 * t1, rtol=1e-14, atol=0)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(baseline="moving", weighting="importance"), "on-policy"),
        (dict(baseline="moving", weighting="naive"), "on-policy"),
        (dict(weighting="naive", truncation=2.0), "truncation"),
        (dict(weighting="importance", truncation=0.0), "truncation must be > 0"),
        (dict(weighting="none", self_normalize=True), "self_normalize"),
        (dict(baseline="none", leave_one_out=True), "leave_one_out"),
        (dict(baseline="mean"), "baseline must be"),
        (dict(weighting="iw"), "weighting must be"),
        (dict(baseline="moving", xi=0.0), "xi"),
        (dict(weighting="naive", proposal="mixture"), "needs weighting='importance'"),
        (dict(weighting="importance", proposal="balance"), "proposal must be"),
    ],
)
def test_invalid_combinations_are_rejected(gen, kwargs, match):
    with pytest.raises(ValueError, match=match):
        PGPELoss(_hp(gen), **kwargs)


def test_importance_weighting_on_policy_equals_pgpe_to_the_bit(gen):
    hp = _hp(gen, torch.float32)
    td = _records(gen, hp, torch.float32)
    td = td[..., td["iteration"][0] == ITERS - 1]
    grads = []
    for weighting in ("none", "importance"):
        hp.zero_grad()
        PGPELoss(hp, baseline="optimal", weighting=weighting)(td)["loss_pgpe"].backward()
        grads.append((hp.eta.grad.clone(), hp.tau.grad.clone()))
    assert torch.equal(grads[0][0], grads[1][0]) and torch.equal(grads[0][1], grads[1][1])


def test_moving_baseline_state_is_carried_between_calls(gen):
    hp = _hp(gen)
    td = _records(gen, hp)
    loss = PGPELoss(hp, baseline="moving", xi=0.25)
    assert torch.isnan(loss.moving_baseline).all()
    loss(td)
    r = td[..., td["iteration"][0] == ITERS - 1]["return"]
    _, state = moving_average_baseline(r, None, 0.25)
    torch.testing.assert_close(loss.moving_baseline, state)
    hp.zero_grad()
    loss(td)["loss_pgpe"].backward()
    b, _ = moving_average_baseline(r, state, 0.25)
    g = pgpe_gradient(td[..., td["iteration"][0] == ITERS - 1]["theta"], r, hp.eta.detach(), hp.tau.detach(), b)
    torch.testing.assert_close(-hp.eta.grad, g.eta, rtol=0, atol=1e-10)
    assert "moving_baseline" in loss.state_dict()


def test_all_equal_returns_give_zero_gradient_and_unchanged_rho(gen):
    hp = _hp(gen, torch.float32)
    td = _records(gen, hp, torch.float32)
    td["return"] = torch.full_like(td["return"], -17.43)
    eta0, tau0 = hp.eta.detach().clone(), hp.tau.detach().clone()
    opt = NormalizedGradientAscent([hp.eta, hp.tau], lr=1.0, trial_dims=1)
    for kwargs in (dict(baseline="optimal"), dict(baseline="optimal", weighting="importance", truncation=2.0), dict(baseline="optimal_per_coordinate", symmetric=True)):
        opt.zero_grad()
        out = PGPELoss(hp, **kwargs)(td)
        out["loss_pgpe"].backward()
        assert torch.equal(hp.eta.grad, torch.zeros_like(eta0)) and torch.equal(hp.tau.grad, torch.zeros_like(tau0))
        assert torch.equal(out["grad_norm"], torch.zeros(B))
        opt.step()
        hp.clamp_tau_()
        assert torch.equal(hp.eta.detach(), eta0) and torch.equal(hp.tau.detach(), tau0)


def test_nan_return_names_the_record(gen):
    hp = _hp(gen)
    td = _records(gen, hp)
    td["return"][1, 4] = float("nan")
    with pytest.raises(ValueError, match=r"returns contains a non-finite value nan at index \(1, 4\)"):
        PGPELoss(hp, weighting="naive")(td)
    assert hp.eta.grad is None


def test_shape_and_key_errors_name_what_is_expected(gen):
    hp = _hp(gen)
    td = _records(gen, hp)
    with pytest.raises(ValueError, match=r"records must have batch size \[\*B, n\] with \*B = \[2\].*got \[18\]"):
        PGPELoss(hp, weighting="naive")(td[0])
    bad = td.clone()
    bad["theta"] = torch.zeros(*bad.batch_size, D + 1, dtype=D64)
    with pytest.raises(ValueError, match=r"'theta' \(theta\) must have shape \[2, 18, 4\]; got \[2, 18, 5\]"):
        PGPELoss(hp, weighting="naive")(bad)
    with pytest.raises(KeyError, match="sample_log_prob"):
        PGPELoss(hp, weighting="importance")(td.exclude("sample_log_prob"))
    mixed = td.clone()
    mixed["iteration"][0, 0] = 7
    with pytest.raises(ValueError, match="differs across trials"):
        PGPELoss(hp)(mixed)


def test_set_keys_renames_the_inputs(gen):
    hp = _hp(gen)
    td = _records(gen, hp)
    renamed = td.rename_key_("theta", "params").rename_key_("return", "R")
    loss = PGPELoss(hp, weighting="naive")
    loss.set_keys(theta="params", returns="R")
    assert loss.in_keys == ["params", "R"]
    out = loss(renamed)
    assert torch.isfinite(out["loss_pgpe"])


def test_high_dimensional_float32_importance_loss_is_finite(gen):
    d, n = 10_000, 20
    hp = GaussianHyperPolicy(torch.zeros(d), 1.0)
    theta = torch.randn(n, d, generator=gen) * 1.05 + 0.1
    td = TensorDict(
        {"theta": theta, "return": torch.randn(n, generator=gen), "sample_log_prob": hyper_log_prob(theta, torch.full((d,), 0.1), torch.full((d,), 1.05))},
        batch_size=[n],
    )
    for kwargs in (dict(truncation=2.0), dict(self_normalize=True)):
        hp.zero_grad()
        out = PGPELoss(hp, weighting="importance", **kwargs)(td)
        out["loss_pgpe"].backward()
        assert torch.isfinite(hp.eta.grad).all() and torch.isfinite(hp.tau.grad).all()
        assert torch.isfinite(out["ess"]) and 1 <= out["ess"].item() <= n
        assert torch.isfinite(out["max_log_weight"])


@pytest.mark.parametrize("weighting", ["none", "importance"])
def test_shaping_and_natural_gradient_options(gen, weighting):
    from pgpe_rl.estimators import centered_ranks, natural_gradient_scale

    hp = _hp(gen)
    td = _records(gen, hp)
    out = PGPELoss(hp, baseline="optimal", weighting=weighting, shaping="centered_rank", natural=True)(td)
    out["loss_pgpe"].backward()
    eta, tau = hp.eta.detach(), hp.tau.detach()
    sel = td[..., td["iteration"][0] == ITERS - 1] if weighting == "none" else td
    u = centered_ranks(sel["return"])
    lw = log_importance_weights(sel["theta"], eta, tau, sel["sample_log_prob"]) if weighting == "importance" else None
    g = pgpe_gradient(sel["theta"], u, eta, tau, pgpe_optimal_baseline(sel["theta"], u, eta, tau, lw), lw)
    s_eta, s_tau = natural_gradient_scale(tau)
    torch.testing.assert_close(-hp.eta.grad, s_eta * g.eta, rtol=0, atol=1e-10)
    torch.testing.assert_close(-hp.tau.grad, s_tau * g.tau, rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="shaping"):
        PGPELoss(hp, shaping="ranks")


# -- one estimator path: the estimate once, the loss an autograd.Function whose backward is it --


def _reference_coefficients(td, eta, tau, baseline, symmetric, weighting, truncation, self_normalize, loo, xi=0.1):
    """The coefficients c = w (R − b) from the pure functions, and the samples they multiply."""
    if weighting == "none":
        td = td[..., td["iteration"][0] == ITERS - 1]
    theta, r = td["theta"], td["return"]
    if symmetric and weighting == "none":
        p = theta.shape[-2] // 2
        r_plus, r_minus = r[..., :p], r[..., p:]
        if baseline == "none":
            b = 0.0
        elif baseline == "moving":
            b, _ = moving_average_baseline(0.5 * (r_plus + r_minus), None, xi)
        else:
            b = symmetric_optimal_baseline(theta, r, eta, tau, per_coordinate=baseline == "optimal_per_coordinate", leave_one_out=loo)
        c_eta, c_tau = symmetric_coefficients(r_plus, r_minus, b)
        return theta[..., :p, :], c_eta, c_tau
    lw = None
    if weighting == "importance":
        lw, _ = truncate_log_weights(log_importance_weights(theta, eta, tau, td["sample_log_prob"]), truncation)
        if self_normalize:
            lw = self_normalize_log_weights(lw)
    if baseline == "none":
        b = 0.0
    elif baseline == "moving":
        b, _ = moving_average_baseline(r, None, xi)
    elif baseline == "optimal_per_coordinate":
        b = pgpe_optimal_baseline_per_coordinate(theta, r, eta, tau, lw, loo)
    elif symmetric:
        b = pgpe_optimal_baseline_blockwise(theta, r, eta, tau, lw, loo)
    else:
        b = pgpe_optimal_baseline(theta, r, eta, tau, lw, loo)
    c_eta, c_tau = advantage_coefficients(r, b, lw)
    return theta, c_eta, c_tau


def _old_surrogate_gradient(theta, c_eta, c_tau, eta, tau):
    """What PGPELoss did before the estimate was computed once: autograd through
    −Σ_trials 1/n Σₙ Σᵢ (c^η log p(θ|η, sg τ) + c^τ log p(θ|sg η, τ))."""
    eta_, tau_ = eta.clone().requires_grad_(), tau.clone().requires_grad_()
    lp_eta = hyper_log_prob_terms(theta, eta_, tau_.detach())
    lp_tau = hyper_log_prob_terms(theta, eta_.detach(), tau_)
    surrogate = ((c_eta * lp_eta).sum(-1) + (c_tau * lp_tau).sum(-1)).mean(-1)
    (-surrogate.sum()).backward()
    return eta_.grad, tau_.grad, surrogate.detach()


@pytest.mark.parametrize("baseline,symmetric,weighting,truncation,self_normalize,loo", COMBOS)
def test_the_composed_path_trains_as_before_to_the_bit(gen, baseline, symmetric, weighting, truncation, self_normalize, loo):
    """Where the fused kernel does not apply the loss's gradient is autograd's through the
    surrogate, once, bit for bit what the loss gave before (the ρ trajectories of the thesis'
    configs on this path are unchanged); its value is the surrogate's."""
    hp = _hp(gen)
    td = _records(gen, hp)
    out = PGPELoss(
        hp, baseline=baseline, symmetric=symmetric, weighting=weighting, truncation=truncation, self_normalize=self_normalize, leave_one_out=loo
    )(td)
    out["loss_pgpe"].backward()
    eta, tau = hp.eta.detach(), hp.tau.detach()
    theta, c_eta, c_tau = _reference_coefficients(td, eta, tau, baseline, symmetric, weighting, truncation, self_normalize, loo)
    g_eta, g_tau, surrogate = _old_surrogate_gradient(theta, c_eta, c_tau, eta, tau)
    assert torch.equal(hp.eta.grad, g_eta) and torch.equal(hp.tau.grad, g_tau)
    torch.testing.assert_close(out["loss_pgpe"], -surrogate.sum(), rtol=1e-13, atol=1e-13)


def _big_reuse(gen, n=400, dtype=D64, batch=(3,), d=12):
    """IW records above the fused path's threshold (n·d ≥ 4096)."""
    eta = torch.randn(*batch, d, generator=gen, dtype=dtype)
    tau = 0.5 + torch.rand(*batch, d, generator=gen, dtype=dtype)
    eta_p = eta + 0.3 * tau * torch.randn(*batch, d, generator=gen, dtype=dtype)
    tau_p = tau * (0.9 + 0.2 * torch.rand(*batch, d, generator=gen, dtype=dtype))
    theta = eta_p.unsqueeze(-2) + tau_p.unsqueeze(-2) * torch.randn(*batch, n, d, generator=gen, dtype=dtype)
    td = TensorDict(
        {
            "theta": theta,
            "return": -(theta - 0.5).square().sum(-1) + 0.1 * torch.randn(*batch, n, generator=gen, dtype=dtype),
            "sample_log_prob": hyper_log_prob(theta, eta_p, tau_p),
        },
        batch_size=[*batch, n],
    )
    return GaussianHyperPolicy(eta, tau), td


@pytest.mark.parametrize("truncation", [None, 2.0])
@pytest.mark.parametrize("natural,shaping", [(False, "none"), (True, "none"), (False, "centered_rank")])
def test_the_fused_path_is_the_composed_estimate_within_rounding(gen, fused_calls, truncation, natural, shaping):
    """IW-PGPE-OB above the threshold takes the fused kernel, once per call; its −∇ρ loss and its
    diagnostics are the composition's up to float rounding (the bound on the rounding change of
    the thesis' IW-PGPE-OB trajectories once their window reaches n·d = 4096: measured ≤ 1e-14
    relative here, bounded at 1e-12)."""
    from pgpe_rl.estimators import centered_ranks, natural_gradient_scale

    hp, td = _big_reuse(gen)
    out = PGPELoss(hp, baseline="optimal", weighting="importance", truncation=truncation, natural=natural, shaping=shaping)(td)
    out["loss_pgpe"].backward()
    assert len(fused_calls) == 1
    eta, tau = hp.eta.detach(), hp.tau.detach()
    theta, r, log_q = td["theta"], td["return"], td["sample_log_prob"]
    if shaping == "centered_rank":
        r = centered_ranks(r)
    lw, mask = truncate_log_weights(log_importance_weights(theta, eta, tau, log_q), truncation)
    b = pgpe_optimal_baseline(theta, r, eta, tau, lw)
    c_eta, c_tau = advantage_coefficients(r, b, lw)
    if natural:
        s_eta, s_tau = natural_gradient_scale(tau)
        c_eta, c_tau = c_eta * s_eta.unsqueeze(-2), c_tau * s_tau.unsqueeze(-2)
    g_eta, g_tau, surrogate = _old_surrogate_gradient(theta, c_eta, c_tau, eta, tau)
    for x, ref in ((hp.eta.grad, g_eta), (hp.tau.grad, g_tau)):
        assert ((x - ref).abs().max() / ref.abs().max()).item() < 1e-12
    torch.testing.assert_close(out["loss_pgpe"], -surrogate.sum(), rtol=1e-12, atol=0)
    torch.testing.assert_close(out["baseline"], b, rtol=1e-12, atol=0)
    torch.testing.assert_close(out["ess"], effective_sample_size(lw), rtol=1e-12, atol=0)
    torch.testing.assert_close(out["max_log_weight"], lw.amax(-1), rtol=0, atol=1e-12)
    torch.testing.assert_close(out["max_weight"], lw.amax(-1).exp(), rtol=1e-12, atol=0)
    assert torch.equal(out["frac_truncated"], mask.to(D64).mean(-1))
    torch.testing.assert_close(out["grad_norm"], torch.sqrt(g_eta.square().sum(-1) + g_tau.square().sum(-1)), rtol=1e-12, atol=0)
    assert out["n_records"].item() == theta.shape[-2] and out["n_records"].dtype == torch.int64


def test_records_that_require_grad_give_the_same_estimate(gen, fused_calls):
    """Records whose θ, return or log q require grad are not read as numpy arrays in grad mode:
    the loss takes the general path (the estimator without gradient), which runs the fused
    kernel once; the same estimate up to rounding, and no gradient into the records."""
    hp, td = _big_reuse(gen)
    loss = PGPELoss(hp, baseline="optimal", weighting="importance", truncation=2.0)
    loss(td)["loss_pgpe"].backward()
    assert len(fused_calls) == 1
    ref = hp.eta.grad.clone(), hp.tau.grad.clone()
    for key in ("theta", "return", "sample_log_prob"):
        hp.eta.grad = hp.tau.grad = None
        grad_td = td.clone()
        grad_td.set(key, td[key].clone().requires_grad_())
        loss(grad_td)["loss_pgpe"].backward()
        for x, r in zip((hp.eta.grad, hp.tau.grad), ref):
            assert ((x - r).abs().max() / r.abs().max()).item() < 1e-12
        assert grad_td[key].grad is None
    assert len(fused_calls) == 4


def test_a_trial_whose_weights_overflow_at_fused_size(gen):
    """Above n·d = 4096 with trial 1's log-weights near 1000 (float64: exp overflows, and one
    record dominates b*): the fused kernel's result there is not finite, so the loss takes the
    scaled composition; trial 0's −∇ρ loss is the composition's on its own records, trial 1's
    is ±inf without NaN, and the loss infinite."""
    hp, td = _big_reuse(gen, batch=(2,))
    td["sample_log_prob"][1] -= 1000.0
    loss = PGPELoss(hp, baseline="optimal", weighting="importance")
    out = loss(td)
    out["loss_pgpe"].backward()
    assert math.isinf(out["loss_pgpe"].item())
    g_eta, g_tau = hp.eta.grad, hp.tau.grad
    assert not (g_eta.isnan().any() or g_tau.isnan().any())
    assert torch.isinf(g_eta[1]).all() and torch.isinf(g_tau[1]).all()
    hp0 = GaussianHyperPolicy(hp.eta.detach()[0].clone(), hp.tau.detach()[0].clone())
    PGPELoss(hp0, baseline="optimal", weighting="importance")(td[0])["loss_pgpe"].backward()
    for x, r in ((g_eta[0], hp0.eta.grad), (g_tau[0], hp0.tau.grad)):
        assert ((x - r).abs().max() / r.abs().max()).item() < 1e-10


def _fresh_grads(hp: GaussianHyperPolicy, td: TensorDict, **kwargs) -> tuple[torch.Tensor, torch.Tensor]:
    """−∇ρ loss of a new loss module on a new hyper-policy holding hp's present ρ (nothing kept)."""
    ref = GaussianHyperPolicy(hp.eta.detach().clone(), hp.tau.detach().clone())
    PGPELoss(ref, **kwargs)(td)["loss_pgpe"].backward()
    return ref.eta.grad, ref.tau.grad


def test_the_loss_sees_every_change_of_rho_between_calls(gen, fused_calls):
    """The module keeps ρ detached and viewed as numpy arrays between calls (``_detached``). Each
    call still estimates at the parameters' present values: after an in-place step, a new
    tensor under ``.data``, the same memory viewed with other strides, ``load_state_dict``, a
    cast, and in a deep copy or an unpickled copy of the module (whose parameters are other
    memory) when the original then moves. Each against a fresh module on the same ρ, bit for
    bit, and every call on the compiled path."""
    import copy
    import io

    kwargs = dict(baseline="optimal", weighting="importance", truncation=2.0)
    hp, td = _big_reuse(gen, batch=(2,))
    loss = PGPELoss(hp, **kwargs)

    def check(module=loss, records=td):
        h = module.hyper_policy
        h.eta.grad = h.tau.grad = None
        module(records)["loss_pgpe"].backward()
        ref = _fresh_grads(h, records, **kwargs)
        assert torch.equal(h.eta.grad, ref[0]) and torch.equal(h.tau.grad, ref[1])

    check()
    with torch.no_grad():  # an optimiser's step: the same memory
        hp.eta.add_(0.05)
        hp.tau.mul_(1.05)
    check()
    hp.eta.data = hp.eta.detach() - 0.1  # other memory under the same parameter
    check()
    hp.tau.data = hp.tau.data.as_strided((2, 12), (1, 2))  # the same memory and shape, other strides
    check()
    views = loss._rho_views
    check()
    assert views is not None and loss._rho_views is views  # ρ unchanged: nothing made again
    other, _ = _big_reuse(torch.Generator().manual_seed(1), batch=(2,))
    hp.load_state_dict(other.state_dict())  # copied into the present memory
    check()
    twin = copy.deepcopy(loss)
    buf = io.BytesIO()
    torch.save(loss, buf)
    buf.seek(0)
    unpickled = torch.load(buf, weights_only=False)
    with torch.no_grad():
        hp.eta.add_(0.2)  # only the original moves
    for module in (loss, twin, unpickled):
        check(module)
    assert not torch.equal(twin.hyper_policy.eta, hp.eta)
    loss.to(torch.float32)
    check(records=td.float())
    # trials [2, 2] whose τ's memory is laid out trial-major: [4, d] is no view of it
    hp4, td4 = _big_reuse(gen, batch=(2, 2))
    loss4 = PGPELoss(hp4, **kwargs)
    hp4.tau.data = hp4.tau.data.transpose(0, 1).contiguous().transpose(0, 1)
    check(loss4, td4)
    with torch.no_grad():
        hp4.tau.mul_(1.05)
    check(loss4, td4)
    assert len(fused_calls) == 2 * 12  # each check's two calls on the compiled path


@pytest.mark.parametrize("dtype,bound", [(torch.bfloat16, 0.1), (torch.float16, 0.03)])
def test_a_half_precision_hyper_policy_takes_the_general_path(gen, fused_calls, monkeypatch, dtype, bound):
    """η, τ in bfloat16 or float16 at fused size: no numpy views are made of them (numpy has no
    bfloat16; the compiled pass takes float32/float64 only), the loss runs the fused kernel's
    torch form, and −∇ρ loss is the float64 estimate within the dtype's rounding (measured
    0.024–0.030 relative for bfloat16, 0.009–0.010 for float16; bounded at about 3×). Under the
    default backend (``"auto"``; ``"numba"`` refuses these dtypes by design)."""
    from pgpe_rl.estimators import _fused

    monkeypatch.setattr(_fused, "BACKEND", "auto")
    kwargs = dict(baseline="optimal", weighting="importance", truncation=2.0)
    hp, td = _big_reuse(gen, batch=(2,))
    ref = _fresh_grads(hp, td, **kwargs)
    half = GaussianHyperPolicy(hp.eta.detach().to(dtype), hp.tau.detach().to(dtype))
    loss = PGPELoss(half, **kwargs)
    for _ in range(2):  # the second call reuses what the first kept
        half.eta.grad = half.tau.grad = None
        loss(td)["loss_pgpe"].backward()
        for x, r in zip((half.eta.grad, half.tau.grad), ref):
            assert x.dtype == dtype
            assert ((x.double() - r).abs().max() / r.abs().max()).item() < bound
    assert loss._rho_views[2] is None
    assert len(fused_calls) == 3  # the reference's call and the two here


def test_the_loss_leaves_the_callers_exploration_type(gen, monkeypatch):
    """PGPELoss samples no policy: its forward runs without TorchRL's exploration-type and
    recurrent-mode contexts (``_without_policy_contexts``), under the caller's settings, and
    the call by keywords (``dispatch``) still gives the call on a TensorDict."""
    import pgpe_rl.objectives.pgpe as module
    from torchrl.envs.utils import ExplorationType, exploration_type, set_exploration_type

    seen = []
    real = module.compiled_whole

    def spy(*args, **kwargs):
        seen.append(exploration_type())
        return real(*args, **kwargs)

    monkeypatch.setattr(module, "compiled_whole", spy)
    hp, td = _big_reuse(gen)
    loss = PGPELoss(hp, baseline="optimal", weighting="importance")
    with set_exploration_type(ExplorationType.RANDOM):
        out = loss(td)
    assert seen == [ExplorationType.RANDOM]
    by_keywords = loss(theta=td["theta"], sample_log_prob=td["sample_log_prob"], **{"return": td["return"]})
    assert len(by_keywords) == len(loss.out_keys)
    for key, value in zip(loss.out_keys, by_keywords):
        assert torch.equal(value, out[key]), key


def test_below_the_threshold_and_other_options_take_the_composition(gen, fused_calls):
    hp, td = _big_reuse(gen, n=300)  # n·d = 3600 < 4096
    PGPELoss(hp, baseline="optimal", weighting="importance")(td)
    assert fused_calls == []
    hp, td = _big_reuse(gen)
    for kwargs in (dict(leave_one_out=True), dict(self_normalize=True), dict(baseline="optimal_per_coordinate"), dict(baseline="none")):
        PGPELoss(hp, weighting="importance", **{"baseline": "optimal", **kwargs})(td)
    PGPELoss(hp, baseline="optimal", weighting="naive")(td)
    assert fused_calls == []


def _frozen_surrogate(theta, c_eta, c_tau, eta0, tau0):
    """S(η, τ) = 1/n Σ (c^η log p(θ|η, τ₀) + c^τ log p(θ|η₀, τ)) summed over trials, with c and
    ρ₀ frozen: the composed surrogate as a function of ρ (what finite differences see)."""

    def s(eta, tau):
        lp_eta = hyper_log_prob_terms(theta, eta, tau0)
        lp_tau = hyper_log_prob_terms(theta, eta0, tau)
        return ((c_eta * lp_eta).sum(-1) + (c_tau * lp_tau).sum(-1)).mean(-1).sum()

    return s


def _estimate(gen, kind):
    """(loss module, ρ₀, estimate, θ used, c_eta, c_tau) for the fused path, a per-coordinate
    composed one, and the natural gradient on the fused path."""
    from pgpe_rl.estimators import natural_gradient_scale

    if kind == "per_coordinate":
        hp = _hp(gen)
        td = _records(gen, hp)
        loss = PGPELoss(hp, baseline="optimal_per_coordinate", weighting="importance", truncation=2.0)
        args = dict(baseline="optimal_per_coordinate", symmetric=False, weighting="importance", truncation=2.0, self_normalize=False, loo=False)
    else:
        hp, td = _big_reuse(gen, n=400, batch=(2,), d=11)
        loss = PGPELoss(hp, baseline="optimal", weighting="importance", natural=kind == "natural")
        args = dict(baseline="optimal", symmetric=False, weighting="importance", truncation=None, self_normalize=False, loo=False)
    eta0, tau0 = hp.eta.detach().clone(), hp.tau.detach().clone()
    with torch.no_grad():
        est = loss.estimate(td["theta"], td["return"], td["sample_log_prob"], eta0, tau0)
    theta, c_eta, c_tau = _reference_coefficients(td, eta0, tau0, **args)
    if kind == "natural":
        s_eta, s_tau = natural_gradient_scale(tau0)
        c_eta, c_tau = c_eta * s_eta.unsqueeze(-2), c_tau * s_tau.unsqueeze(-2)
    return eta0, tau0, est, theta, c_eta, c_tau


@pytest.mark.parametrize("kind", ["fused", "per_coordinate", "natural"])
def test_estimator_surrogate_passes_gradcheck(gen, kind):
    """The Function's value at any ρ′ is the frozen composed surrogate, and its backward is the
    derivative of its value (torch.autograd.gradcheck, float64; at ρ′ = ρ₀ it is the estimate)."""
    from pgpe_rl.objectives.pgpe import EstimatorSurrogate

    eta0, tau0, est, theta, c_eta, c_tau = _estimate(gen, kind)
    frozen = _frozen_surrogate(theta, c_eta, c_tau, eta0, tau0)

    def f(eta, tau):
        return EstimatorSurrogate.apply(eta, tau, eta0, tau0, est)

    eta = (eta0 + 0.05 * torch.randn(eta0.shape, generator=gen, dtype=D64)).requires_grad_()
    tau = (tau0 * (1.0 + 0.05 * torch.rand(tau0.shape, generator=gen, dtype=D64))).requires_grad_()
    torch.testing.assert_close(f(eta, tau), -frozen(eta, tau), rtol=1e-11, atol=1e-11)
    assert torch.autograd.gradcheck(f, (eta, tau))
    assert torch.autograd.gradcheck(f, (eta0.clone().requires_grad_(), tau0.clone().requires_grad_()))


@pytest.mark.parametrize("kind", ["fused", "per_coordinate", "natural"])
def test_the_estimate_passes_gradcheck_against_the_composed_surrogate(gen, kind):
    """gradcheck with the composed surrogate's value (frozen coefficients, by finite differences)
    against the loss module's estimate as the backward: the fused kernel's estimate is the
    derivative of the readable form."""
    eta0, tau0, est, theta, c_eta, c_tau = _estimate(gen, kind)
    frozen = _frozen_surrogate(theta, c_eta, c_tau, eta0, tau0)

    class Check(torch.autograd.Function):
        @staticmethod
        def forward(ctx, eta, tau):
            return -frozen(eta, tau)

        @staticmethod
        def backward(ctx, grad_output):  # the estimate at ρ₀, where gradcheck evaluates it
            return -grad_output * est.grad.eta, -grad_output * est.grad.tau

    assert torch.autograd.gradcheck(Check.apply, (eta0.clone().requires_grad_(), tau0.clone().requires_grad_()), rtol=1e-6, atol=1e-8)


def _with_samplers(gen, hp):
    """:func:`_records` plus each record's sampler (``sampler_eta``/``sampler_tau``), recovered
    from the draws: the newest iteration's is ρ, the older ones' the shifted ρ′ it drew from."""
    eta, tau = hp.eta.detach(), hp.tau.detach()
    g = torch.Generator().manual_seed(7)
    samplers = [(eta + 0.3 * torch.randn(eta.shape, generator=g, dtype=D64), tau * (0.8 + 0.4 * torch.rand(tau.shape, generator=g, dtype=D64)))
                for _ in range(ITERS - 1)] + [(eta, tau)]
    parts = []
    for it, (e, t) in enumerate(samplers):
        eps = t.unsqueeze(-2) * torch.randn(*B, 2 * P, D, generator=gen, dtype=D64)
        theta = e.unsqueeze(-2) + eps
        parts.append(TensorDict({
            "theta": theta, "return": -(theta - 0.5).square().sum(-1),
            "sample_log_prob": hyper_log_prob(theta, e, t), "iteration": torch.full((*B, 2 * P), it),
            "sampler_eta": e.unsqueeze(-2).expand(*B, 2 * P, D), "sampler_tau": t.unsqueeze(-2).expand(*B, 2 * P, D),
        }, batch_size=[*B, 2 * P]))
    return torch.cat(parts, -1)


def test_mixture_proposal_weighs_each_record_against_the_window_of_samplers(gen):
    """proposal="mixture": the loss's gradient is IW-PGPE-OB's with log q = the mixture's log
    density (pgpe_rl.estimators.mixture_log_prob, grouped by iteration); it differs from the
    own-sampler weights, and grouping by iteration equals the sum over every record's sampler."""
    from pgpe_rl.estimators import iw_pgpe_ob_gradient, mixture_log_prob

    hp = _hp(gen)
    td = _with_samplers(gen, hp)
    theta, s_eta, s_tau = td["theta"], td["sampler_eta"], td["sampler_tau"]
    log_mix = mixture_log_prob(theta, s_eta, s_tau, td["iteration"][0])
    torch.testing.assert_close(log_mix, mixture_log_prob(theta, s_eta, s_tau), rtol=0, atol=1e-12)
    grads = {}
    for proposal in ("sampler", "mixture"):
        hp.eta.grad = hp.tau.grad = None
        loss = PGPELoss(hp, baseline="optimal", weighting="importance", truncation=2.0, proposal=proposal)
        loss(td)["loss_pgpe"].backward()
        grads[proposal] = torch.cat([hp.eta.grad, hp.tau.grad], -1).clone()
    want, _ = iw_pgpe_ob_gradient(theta, td["return"], hp.eta.detach(), hp.tau.detach(), log_mix, truncation=2.0)
    torch.testing.assert_close(grads["mixture"], -torch.cat([want.eta, want.tau], -1), rtol=1e-10, atol=1e-12)
    assert not torch.allclose(grads["mixture"], grads["sampler"])
    with pytest.raises(KeyError, match="sampler_eta"):
        PGPELoss(hp, weighting="importance", proposal="mixture")(td.exclude("sampler_eta"))


def _drifting_window(seed: int, trials: int, iters: int, per_iter: int, d: int):
    """A window of ``iters`` iterations per trial, each drawn from its own ρ′ (older ones farther
    from the current ρ and wider), oldest first, with the iteration and log q of each record."""
    g = torch.Generator().manual_seed(seed)
    eta = torch.randn(trials, d, generator=g, dtype=D64)
    tau = 0.5 + torch.rand(trials, d, generator=g, dtype=D64)
    thetas, log_qs = [], []
    for k in range(iters):
        age = iters - 1 - k
        eta_k = eta + 0.4 * age * tau * torch.randn(trials, d, generator=g, dtype=D64)
        tau_k = tau * (1.0 + 0.3 * age * torch.rand(trials, d, generator=g, dtype=D64))
        th = eta_k[:, None] + tau_k[:, None] * torch.randn(trials, per_iter, d, generator=g, dtype=D64)
        thetas.append(th)
        log_qs.append(hyper_log_prob(th, eta_k, tau_k))
    theta, log_q = torch.cat(thetas, 1), torch.cat(log_qs, 1)
    returns = -(theta - 0.5).square().sum(-1) + 0.3 * torch.randn(theta.shape[:-1], generator=g, dtype=D64)
    iteration = torch.arange(iters).repeat_interleave(per_iter).expand(trials, -1).clone()
    # the search has moved since the newest draw, and narrowed
    eta = eta + 0.6 * tau * torch.randn(trials, d, generator=g, dtype=D64)
    tau = 0.6 * tau
    records = TensorDict({"theta": theta, "return": returns, "sample_log_prob": log_q, "iteration": iteration},
                         batch_size=[trials, iters * per_iter])
    return eta, tau, records


@pytest.mark.parametrize("truncation", [None, 2.0])
@pytest.mark.parametrize("baseline", ["optimal", "none"])
@pytest.mark.parametrize("per_iter,d", [(4, 3), (120, 12)])
def test_max_ess_window_is_the_estimate_on_each_trials_kept_records(truncation, baseline, per_iter, d):
    """reuse_window='max_ess': per trial, −∇ρ loss, b* and the ESS are those of PGPELoss on that
    trial's newest K iterations alone (the K of max_ess_window), trials choosing different K;
    also where the window passed in is above the fused kernel's n·d = 4096 (600 × 12), whose
    compiled call would read every record."""
    from pgpe_rl.estimators import max_ess_window

    eta, tau, records = _drifting_window(16, trials=6, iters=5, per_iter=per_iter, d=d)
    hp = GaussianHyperPolicy(eta.clone(), tau.clone())
    loss = PGPELoss(hp, baseline=baseline, weighting="importance", truncation=truncation, reuse_window="max_ess")
    out = loss(records)
    out["loss_pgpe"].backward()
    log_w, _ = truncate_log_weights(log_importance_weights(records["theta"], eta, tau, records["sample_log_prob"]), truncation)
    keep = max_ess_window(log_w, records["iteration"])
    kept = keep.sum(-1).tolist()
    assert len(set(kept)) > 1 and min(kept) < keep.shape[-1], kept  # the rule bites, differently per trial
    for b in range(eta.shape[0]):
        sub = records[b][keep[b]]
        hp_b = GaussianHyperPolicy(eta[b].clone(), tau[b].clone())
        ref = PGPELoss(hp_b, baseline=baseline, weighting="importance", truncation=truncation)(sub)
        ref["loss_pgpe"].backward()
        torch.testing.assert_close(hp.eta.grad[b], hp_b.eta.grad, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(hp.tau.grad[b], hp_b.tau.grad, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(out["baseline"][b], ref["baseline"], rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(out["ess"][b], ref["ess"], rtol=1e-10, atol=1e-12)
        for key in ("max_log_weight", "frac_truncated"):  # the diagnostics, too, are the kept records'
            torch.testing.assert_close(out[key][b], ref[key], rtol=1e-10, atol=1e-12)
    if truncation is not None:
        assert bool((out["frac_truncated"] > 0).any())  # the fraction is tested where something is capped
    if per_iter == 4:  # (at 120 per iteration the dropped records' weights are ~0: the ESS barely moves)
        fixed = PGPELoss(GaussianHyperPolicy(eta.clone(), tau.clone()), baseline=baseline, weighting="importance",
                         truncation=truncation)(records)
        assert not torch.allclose(fixed["ess"], out["ess"])  # and it is not the fixed window


def test_max_ess_window_needs_what_it_supports():
    hp = GaussianHyperPolicy(torch.zeros(2), torch.ones(2))
    for kwargs, text in [({"weighting": "naive"}, "weighting='importance'"),
                         ({"weighting": "importance", "symmetric": True}, "symmetric=False"),
                         ({"weighting": "importance", "baseline": "moving"}, "baseline 'optimal' or 'none'"),
                         ({"weighting": "importance", "proposal": "mixture"}, "proposal='sampler'"),
                         ({"weighting": "importance", "shaping": "centered_rank"}, "shaping='none'")]:
        with pytest.raises(ValueError, match=text):
            PGPELoss(hp, reuse_window="max_ess", **kwargs)
    with pytest.raises(ValueError, match="reuse_window must be"):
        PGPELoss(hp, weighting="importance", reuse_window="ess")
    loss = PGPELoss(hp, weighting="importance", reuse_window="max_ess")
    records = TensorDict({"theta": torch.zeros(3, 2), "return": torch.zeros(3), "sample_log_prob": torch.zeros(3)}, batch_size=[3])
    with pytest.raises(KeyError, match="iteration"):
        loss(records)


def _fault(kind: str, hp: GaussianHyperPolicy, td: TensorDict) -> str:
    """Inject one bad input (the newest iteration's records, which every option reads);
    return the name the error must give."""
    newest = td["iteration"][0] == ITERS - 1
    j = int(newest.nonzero()[1])
    if kind == "nan_return":
        td["return"][1, j] = float("nan")
        return r"returns contains a non-finite value nan at index \(1, \d+\)"
    if kind == "inf_theta":
        td["theta"][0, j, 2] = float("inf")
        return r"theta contains a non-finite value inf"
    with torch.no_grad():
        if kind == "tau_not_positive":
            hp.tau[1, 3] = -0.2
            return r"tau must be > 0 everywhere \(standard deviations\); got -0.2 at index \(1, 3\)"
        hp.eta[0, 1] = float("nan")
        return r"eta contains a non-finite value nan at index \(0, 1\)"


FAULTS = ["nan_return", "inf_theta", "tau_not_positive", "nan_eta"]


@pytest.mark.parametrize("fault", FAULTS)
@pytest.mark.parametrize("baseline,symmetric,weighting,truncation,self_normalize,loo", COMBOS)
def test_bad_input_is_refused_on_every_option_combination(gen, fault, baseline, symmetric, weighting, truncation,
                                                          self_normalize, loo):
    """RELIABILITY.md: a NaN return, a non-finite θ, τ ≤ 0 or a NaN η gets a ValueError naming
    it, before any state changes (the moving average keeps its value, no gradient is written),
    on every path of the module: before session 41 the paths of ``baseline="none"`` and
    ``"moving"`` without importance weights checked nothing (a NaN loss, finite gradients of
    nothing, and the moving state poisoned for every later call)."""
    hp = _hp(gen)
    td = _records(gen, hp)
    loss = PGPELoss(hp, baseline=baseline, symmetric=symmetric, weighting=weighting, truncation=truncation,
                    self_normalize=self_normalize, leave_one_out=loo)
    _assert_refused_before_any_change(loss, hp, td, fault)


def _assert_refused_before_any_change(loss, hp, td, fault):
    """One good call (the moving average then holds a value), the fault, then: the ValueError it
    must give, no gradient written, the moving average as it was."""
    loss(td)
    state = loss.moving_baseline.clone()
    match = _fault(fault, hp, td)
    with pytest.raises(ValueError, match=match):
        loss(td)["loss_pgpe"].backward()
    assert hp.eta.grad is None and hp.tau.grad is None
    assert torch.equal(loss.moving_baseline, state) or (state.isnan().all() and loss.moving_baseline.isnan().all())


OTHER_OPTIONS = [
    dict(shaping="centered_rank"), dict(shaping="centered_rank", baseline="none", weighting="naive"),
    dict(shaping="centered_rank", baseline="moving"), dict(natural=True), dict(natural=True, baseline="none"),
    dict(weighting="importance", proposal="mixture"), dict(weighting="importance", reuse_window="max_ess"),
    dict(weighting="importance", baseline="none", reuse_window="max_ess", truncation=2.0),
]


@pytest.mark.parametrize("fault", FAULTS)
@pytest.mark.parametrize("kwargs", OTHER_OPTIONS, ids=lambda k: ",".join(f"{a}={b}" for a, b in k.items()))
def test_bad_input_is_refused_with_the_other_options(gen, fault, kwargs):
    """The same for the options beyond the thesis: centred ranks (which would turn a NaN return
    into a finite rank), the natural gradient, the mixture proposal and the max-ESS window."""
    hp = _hp(gen)
    td = _with_samplers(gen, hp)
    _assert_refused_before_any_change(PGPELoss(hp, **kwargs), hp, td, fault)


@pytest.mark.parametrize("dtype", [torch.bool, torch.complex128])
def test_returns_or_theta_that_are_not_real_numbers_are_named(gen, dtype):
    """A bool or complex return or θ: before session 41 torch's own error ("Subtraction, the `-`
    operator, with two bool tensors", "isneginf does not support complex inputs") named nothing."""
    hp = _hp(gen)
    td = _records(gen, hp)
    for key, name in (("return", "return"), ("theta", "theta")):
        bad = td.clone()
        bad[key] = bad[key].to(dtype)
        with pytest.raises(ValueError, match=rf"records entry '{key}' \({name}\) must hold real numbers; got {dtype}"):
            PGPELoss(hp, weighting="importance")(bad)


@pytest.mark.parametrize("weighting", ["none", "naive", "importance"])
def test_the_records_of_in_keys_give_the_loss_of_the_whole_records(gen, weighting):
    """TorchRL's habit, ``loss(records.select(*loss.in_keys))``, on a window of 3 iterations: the
    same estimate as on the whole records. Before session 41 in_keys lacked ``iteration``, which
    weighting="none" reads to keep the newest iteration: PGPE-OB became NIW-PGPE-OB (18 records
    instead of 6) without a word."""
    hp = _hp(gen)
    td = _records(gen, hp)
    loss = PGPELoss(hp, weighting=weighting)
    whole, selected = loss(td), loss(td.select(*loss.in_keys))
    assert int(whole["n_records"]) == (2 * P if weighting == "none" else ITERS * 2 * P)
    for key in ("loss_pgpe", "n_records", "grad_norm", "baseline"):
        assert torch.equal(whole[key], selected[key]), key


@pytest.mark.parametrize("how", ["torch.save", "deepcopy"])
def test_a_saved_and_loaded_loss_estimates_at_the_current_rho(gen, how):
    """A PGPELoss that has run once (its views of ρ cached for the compiled pass), saved whole and
    loaded (torch.save/torch.load, or deepcopy), then stepped: its estimate is a fresh loss's at
    the new ρ. Before session 41 the loaded numpy views were copies apart from the parameters'
    memory while the detached tensors still shared it, and a torch.load-ed loss estimated at the
    ρ of the save on every call (grad_norm 8.94 again and again)."""
    import copy
    import io

    hp = GaussianHyperPolicy(torch.zeros(10, dtype=D64), 1.0)
    theta = hp.sample(500, generator=gen)  # n·d = 5000: the fused kernel's compiled pass
    td = TensorDict({"theta": theta, "return": -(theta - 1.0).square().sum(-1), "sample_log_prob": hp.log_prob(theta).detach()}, [500])
    loss = PGPELoss(hp, weighting="importance")
    loss(td)
    if how == "deepcopy":
        other = copy.deepcopy(loss)
    else:
        buf = io.BytesIO()
        torch.save(loss, buf)
        buf.seek(0)
        other = torch.load(buf, weights_only=False)
    opt = torch.optim.SGD(other.hyper_policy.parameters(), lr=0.05)
    for _ in range(3):
        opt.zero_grad()
        out = other(td)
        fresh = PGPELoss(GaussianHyperPolicy(other.hyper_policy.eta.detach().clone(), other.hyper_policy.tau.detach().clone()),
                         weighting="importance")(td)
        torch.testing.assert_close(out["grad_norm"], fresh["grad_norm"], rtol=1e-12, atol=0)
        out["loss_pgpe"].backward()
        opt.step()


def test_records_first_as_torchrls_replay_buffer_holds_them_are_told_how_to_turn(gen):
    """[n, *B] (TorchRL's ReplayBuffer stores and samples records first) and a TensorDict without
    batch dims get an error that says the fix; the [*B, n] records it names then pass."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    hp = _hp(gen)  # *B = [2]
    td = _records(gen, hp)  # [2, 18]
    rb = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=5)
    rb.extend(td.movedim(-1, 0))  # records first: [18, 2]
    sample = rb.sample()
    loss = PGPELoss(hp, weighting="naive")
    with pytest.raises(ValueError, match=r"got \[5, 2\]: records first, \[n, \*B\], as TorchRL's ReplayBuffer .*movedim\(0, -1\)"):
        loss(sample)
    assert int(loss(sample.movedim(0, -1).exclude("index"))["n_records"]) == 5
    flat = TensorDict({k: td[k] for k in ("theta", "return")}, batch_size=[])
    with pytest.raises(ValueError, match=r"got \[\]: a TensorDict without batch dims .*auto_batch_size_"):
        loss(flat)
