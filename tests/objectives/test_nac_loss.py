"""EpisodicNACLoss: −∇ loss is the eNAC / TIW-eNAC natural gradient (§2.3.2, §4.3.2), and with
the thesis' optimizer the step is θ ← θ + c g/‖g‖."""

from __future__ import annotations

import pytest
import torch

from pgpe_rl.estimators import effective_sample_size, enac_gradient, trajectory_log_weights, truncate_log_weights
from pgpe_rl.objectives import EpisodicNACLoss
from pgpe_rl.optim import NormalizedGradientAscent

from ._gaussian_records import D64, gaussian_policy, gaussian_records


@pytest.mark.parametrize("weighting,truncation", [("none", None), ("naive", None), ("importance", None), ("importance", 2.0)])
def test_minus_gradient_of_loss_is_the_natural_gradient(gen, weighting, truncation):
    pol = gaussian_policy(gen)
    td = gaussian_records(gen, pol)
    out = EpisodicNACLoss(pol, weighting=weighting, truncation=truncation)(td)
    out["loss_enac"].backward()
    mu, sigma = pol.mu.detach(), pol.sigma.detach()
    sel = td[..., td["iteration"][0] == 2] if weighting == "none" else td
    a, f, r = sel["action"], sel["features"], sel["return"]
    lw = None
    if weighting == "importance":
        lw, _ = truncate_log_weights(trajectory_log_weights(a, f, mu, sigma, sel["sample_log_prob"]), truncation)
    g, b = enac_gradient(a, f, mu, sigma, r, lw)
    torch.testing.assert_close(-pol.mu.grad, g.mu, rtol=0, atol=1e-12)
    torch.testing.assert_close(-pol.sigma.grad, g.sigma, rtol=0, atol=1e-12)
    torch.testing.assert_close(out["baseline"], b, rtol=0, atol=1e-12)
    torch.testing.assert_close(out["grad_norm"], g.norm(), rtol=0, atol=1e-12)
    assert int(out["n_records"]) == r.shape[-1]
    if lw is None:  # unweighted records: each counts once
        assert torch.equal(out["ess"], torch.full(r.shape[:-1], float(r.shape[-1]), dtype=out["ess"].dtype))
    else:
        torch.testing.assert_close(out["ess"], effective_sample_size(lw), rtol=0, atol=1e-12)
        if truncation is not None:
            assert (out["max_weight"] <= 2.0 + 1e-12).all() and (out["frac_truncated"] > 0).any()


def test_thesis_step_is_c_times_the_unit_natural_gradient(gen):
    pol = gaussian_policy(gen)
    td = gaussian_records(gen, pol)
    loss = EpisodicNACLoss(pol, weighting="importance", truncation=2.0)
    mu0, sigma0 = pol.mu.detach().clone(), pol.sigma.detach().clone()
    g, _ = enac_gradient(td["action"], td["features"], mu0, sigma0, td["return"],
                         truncate_log_weights(trajectory_log_weights(td["action"], td["features"], mu0, sigma0, td["sample_log_prob"]), 2.0)[0])
    opt = NormalizedGradientAscent([pol.mu, pol.sigma], lr=0.7, trial_dims=1)
    loss(td)["loss_enac"].backward()
    opt.step()
    norm = g.norm()
    torch.testing.assert_close(pol.mu.detach() - mu0, 0.7 * g.mu / norm[:, None, None], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(pol.sigma.detach() - sigma0, 0.7 * g.sigma / norm[:, None], rtol=1e-10, atol=1e-12)


def test_equal_returns_leave_the_policy_unchanged_bit_for_bit(gen):
    pol = gaussian_policy(gen)
    td = gaussian_records(gen, pol)
    td["return"] = torch.full_like(td["return"], -17.43)
    before = [p.detach().clone() for p in (pol.mu, pol.sigma)]
    opt = NormalizedGradientAscent([pol.mu, pol.sigma], lr=1.0, trial_dims=1)
    EpisodicNACLoss(pol, weighting="importance", truncation=2.0)(td)["loss_enac"].backward()
    opt.step()
    assert torch.equal(pol.mu, before[0]) and torch.equal(pol.sigma, before[1])


def test_on_policy_weights_are_one_and_keys_can_be_renamed(gen):
    pol = gaussian_policy(gen)
    td = gaussian_records(gen, pol)
    td = td[..., td["iteration"][0] == 2]
    out = EpisodicNACLoss(pol, weighting="importance")(td)
    assert torch.equal(out["max_log_weight"], torch.zeros(2, dtype=D64))
    renamed = td.rename_key_("return", "R")
    loss = EpisodicNACLoss(pol)
    loss.set_keys(returns="R")
    torch.testing.assert_close(loss(renamed)["baseline"], out["baseline"], rtol=1e-12, atol=1e-12)


def test_errors(gen):
    pol = gaussian_policy(gen)
    with pytest.raises(ValueError, match="truncation applies"):
        EpisodicNACLoss(pol, weighting="naive", truncation=2.0)
    with pytest.raises(ValueError, match="weighting must be"):
        EpisodicNACLoss(pol, weighting="magic")  # type: ignore[arg-type]
    td = gaussian_records(gen, pol)
    with pytest.raises(KeyError, match="sample_log_prob"):
        EpisodicNACLoss(pol, weighting="importance")(td.exclude("sample_log_prob"))
