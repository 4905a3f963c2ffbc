"""RewardWeightedRegression: step(records) replaces (M, σ) by the RWR / R³ M-step (§2.3.4, §4.3.2)."""

from __future__ import annotations

import pytest
import torch

import pgpe_rl.objectives.rwr as rwr_module
from pgpe_rl.estimators import (
    effective_sample_size,
    rwr_return_log_weights,
    rwr_update,
    trajectory_log_weights,
    truncate_log_weights,
)
from pgpe_rl.objectives import RewardWeightedRegression

from ._gaussian_records import D64, gaussian_policy, gaussian_records


@pytest.mark.parametrize("weighting,transform,flatten,truncation", [
    ("none", "shift", 1.0, None), ("none", "exp", 1.0, None), ("naive", "shift", 1.0, None),
    ("importance", "shift", 1.0, None), ("importance", "exp", 0.5, None), ("importance", "shift", 1.0, 2.0),
])
def test_step_writes_the_m_step(gen, weighting, transform, flatten, truncation):
    pol = gaussian_policy(gen)
    td = gaussian_records(gen, pol)
    mu0, sigma0 = pol.mu.detach().clone(), pol.sigma.detach().clone()
    upd = RewardWeightedRegression(pol, weighting=weighting, transform=transform, flatten=flatten, truncation=truncation)
    out = upd.step(td)
    sel = td[..., td["iteration"][0] == 2] if weighting == "none" else td
    a, f, r = sel["action"], sel["features"], sel["return"]
    log_u, ref = rwr_return_log_weights(r, transform)
    total = log_u
    if weighting == "importance":
        lw, _ = truncate_log_weights(trajectory_log_weights(a, f, mu0, sigma0, sel["sample_log_prob"]), truncation)
        total = log_u + flatten * lw
        torch.testing.assert_close(out["max_log_weight"], lw.amax(-1), rtol=0, atol=1e-12)
    mu, sigma = rwr_update(a, f, total)
    torch.testing.assert_close(pol.mu.detach(), mu, rtol=0, atol=1e-12)
    torch.testing.assert_close(pol.sigma.detach(), sigma.clamp(min=0.05), rtol=0, atol=1e-12)
    torch.testing.assert_close(out["baseline"], ref, rtol=0, atol=0)
    torch.testing.assert_close(out["ess"], effective_sample_size(total), rtol=0, atol=1e-12)
    step = torch.sqrt((mu - mu0).square().sum((-1, -2)) + (sigma - sigma0).square().sum(-1))
    torch.testing.assert_close(out["grad_norm"], step, rtol=1e-12, atol=1e-12)
    assert int(out["n_records"]) == r.shape[-1] and torch.equal(out["clamped"], torch.zeros(2, dtype=torch.long))


def test_flatten_zero_is_naive_reuse(gen):
    pol = gaussian_policy(gen)
    td = gaussian_records(gen, pol)
    a = gaussian_policy(torch.Generator().manual_seed(1))
    a.load_state_dict(pol.state_dict())
    RewardWeightedRegression(pol, weighting="importance", flatten=0.0).step(td)
    RewardWeightedRegression(a, weighting="naive").step(td)
    torch.testing.assert_close(pol.mu, a.mu, rtol=0, atol=1e-12)


def test_sigma_floor_is_applied_and_counted(gen):
    """Actions exactly linear in the features: σ̂ = 0, set to the floor 0.05."""
    pol = gaussian_policy(gen)
    td = gaussian_records(gen, pol)
    td["action"] = td["features"] @ pol.mu.detach()[:, None]
    out = RewardWeightedRegression(pol, weighting="naive").step(td)
    assert torch.equal(pol.sigma.detach(), torch.full((2, 2), 0.05, dtype=D64))
    assert torch.equal(out["clamped"], torch.full((2,), 2))


def test_trials_with_all_returns_equal_are_left_unchanged(gen):
    """No information in the reward weights: that trial keeps (M, σ) bit for bit (under 'shift'
    every weight would be 0), the other trial is updated."""
    pol = gaussian_policy(gen)
    td = gaussian_records(gen, pol)
    td["return"][0] = -17.43
    before = [p.detach().clone() for p in (pol.mu, pol.sigma)]
    out = RewardWeightedRegression(pol, weighting="naive").step(td)
    assert torch.equal(pol.mu[0], before[0][0]) and torch.equal(pol.sigma[0], before[1][0])
    mu, _ = rwr_update(td["action"][1], td["features"][1], rwr_return_log_weights(td["return"][1])[0])
    torch.testing.assert_close(pol.mu.detach()[1], mu, rtol=0, atol=1e-12)
    assert out["ess"][0] == 18.0 and out["grad_norm"][0] == 0


def test_a_non_finite_update_changes_nothing(gen, monkeypatch):
    pol = gaussian_policy(gen)
    td = gaussian_records(gen, pol)
    before = pol.state_dict()
    before = {k: v.clone() for k, v in before.items()}
    monkeypatch.setattr(rwr_module, "rwr_update", lambda *a, **k: (torch.full_like(pol.mu, float("nan")), pol.sigma.detach()))
    with pytest.raises(FloatingPointError, match="not updated"):
        RewardWeightedRegression(pol).step(td)
    assert all(torch.equal(v, pol.state_dict()[k]) for k, v in before.items())


def test_keys_and_errors(gen):
    pol = gaussian_policy(gen)
    td = gaussian_records(gen, pol)
    upd = RewardWeightedRegression(pol, weighting="naive").set_keys(returns="R")
    upd.step(td.rename_key_("return", "R"))
    with pytest.raises(ValueError, match="'rewards' is not a key"):
        upd.set_keys(rewards="x")
    with pytest.raises(ValueError, match="flatten"):
        RewardWeightedRegression(pol, flatten=2.0)
    with pytest.raises(ValueError, match="truncation applies"):
        RewardWeightedRegression(pol, truncation=2.0)
    with pytest.raises(ValueError, match="needs returns ≥ 0"):
        RewardWeightedRegression(pol, weighting="naive", transform="none").step(td.rename_key_("R", "return"))
