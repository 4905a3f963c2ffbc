"""PGPELoss: −∇ρ loss equals the closed-form estimator for every option combination."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict

from pgpe_rl.distributions import GaussianHyperPolicy
from pgpe_rl.estimators import (
    effective_sample_size,
    hyper_log_prob,
    log_importance_weights,
    moving_average_baseline,
    pgpe_gradient,
    pgpe_optimal_baseline,
    pgpe_optimal_baseline_blockwise,
    pgpe_optimal_baseline_per_coordinate,
    self_normalize_log_weights,
    symmetric_optimal_baseline,
    symmetric_pgpe_gradient,
    truncate_log_weights,
)
from pgpe_rl.objectives import PGPELoss
from pgpe_rl.optim import NormalizedGradientAscent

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
