"""Tests written for mutants of the REINFORCE-family loss modules and the RWR updater that
survived the mutation run (docs/testing.md, "Mutation testing"): their options' defaults and
checks (each error's type and the field and value its message names), the record keys they read
(``in_keys``, and calling the loss with those keys as keywords), and an accepted boundary value
used as given. The mutants each one kills are named in its docstring (mutmut's names, in
pgpe_rl.objectives.<module>; ǁ written as .)."""

from __future__ import annotations

import pytest
import torch

from pgpe_rl.estimators import (
    enac_regression,
    flat_trajectory_scores,
    reinforce_gradient,
    reinforce_optimal_baseline,
    rwr_return_log_weights,
    rwr_update,
)
from pgpe_rl.objectives import EpisodicNACLoss, GaussianReinforceLoss, RewardWeightedRegression

from ._gaussian_records import gaussian_policy, gaussian_records

RECORD_KEYS = ["features", "action", "return"]


def _newest(td):
    return td[..., td["iteration"][0] == td["iteration"].max()]


# -- the record keys the loss modules read ----------------------------------------------------------


@pytest.mark.parametrize("cls", [EpisodicNACLoss, GaussianReinforceLoss])
@pytest.mark.parametrize("weighting", ["none", "naive", "importance"])
def test_in_keys_are_the_records_read_and_serve_as_keywords(gen, cls, weighting):
    """nac.EpisodicNACLoss._record_keys__mutmut_3–_6 and reinforce.GaussianReinforceLoss.
    _record_keys__mutmut_3–_6 (sample_log_prob read for the wrong weighting, or None read
    instead), nac.EpisodicNACLoss.__init____mutmut_16 (in_keys initialised to "" instead of
    computed): in_keys are the features, actions and returns, and the behaviour log-likelihood
    exactly when the weighting is "importance"; calling the loss with those keys as keywords
    gives what the TensorDict call gives (the newest iteration's records)."""
    pol = gaussian_policy(gen)
    td = _newest(gaussian_records(gen, pol))
    loss = cls(pol, weighting=weighting)
    want = RECORD_KEYS + (["sample_log_prob"] if weighting == "importance" else [])
    assert loss.in_keys == want + (["iteration"] if weighting == "none" else [])  # the newest iteration's, session 41
    by_td = loss(td)
    by_keywords = dict(zip(loss.out_keys, loss(**{key: td[key] for key in want})))  # a tuple in out_keys order
    for key in ("baseline", "ess", "grad_norm"):
        torch.testing.assert_close(by_keywords[key], by_td[key], rtol=0, atol=0)


# -- EpisodicNACLoss ------------------------------------------------------------------------------------


def test_nac_loss_accepts_ridge_zero_and_uses_it(gen):
    """nac.EpisodicNACLoss.__init____mutmut_8 (ridge > 0 required instead of ≥ 0): ridge = 0 (the
    plain solve, 18 records for p + 1 = 9 unknowns) is accepted and is the regression without a
    ridge."""
    pol = gaussian_policy(gen)
    td = gaussian_records(gen, pol)
    loss = EpisodicNACLoss(pol, weighting="naive", ridge=0.0)
    out = loss(td)
    scores = flat_trajectory_scores(td["action"], td["features"], pol.mu.detach(), pol.sigma.detach())
    g, j = enac_regression(scores, td["return"], ridge=0.0)
    torch.testing.assert_close(out["baseline"], j, rtol=0, atol=1e-12)
    torch.testing.assert_close(out["grad_norm"], g.norm(dim=-1), rtol=1e-12, atol=1e-12)


def test_nac_loss_negative_ridge_is_named(gen):
    """nac.EpisodicNACLoss.__init____mutmut_10 (the message dropped)."""
    with pytest.raises(ValueError, match=r"^ridge must be ≥ 0; got -1\.0$"):
        EpisodicNACLoss(gaussian_policy(gen), ridge=-1.0)


# -- GaussianReinforceLoss ------------------------------------------------------------------------------


def test_reinforce_loss_defaults_are_on_policy_without_leave_one_out(gen):
    """reinforce.GaussianReinforceLoss.__init____mutmut_3/_4 (the default weighting not "none")
    and _7 (leave_one_out on by default): the default loss uses the newest iteration's records
    with the optimal constant baseline, −∇ loss = the REINFORCE estimate with it; the
    leave-one-out baselines would give another gradient on these records."""
    pol = gaussian_policy(gen)
    td = gaussian_records(gen, pol)
    loss = GaussianReinforceLoss(pol)
    loss(td)["loss_reinforce"].backward()
    sel = _newest(td)
    a, f, r = sel["action"], sel["features"], sel["return"]
    mu, sigma = pol.mu.detach(), pol.sigma.detach()
    g = reinforce_gradient(a, f, mu, sigma, r, reinforce_optimal_baseline(a, f, mu, sigma, r))
    torch.testing.assert_close(-pol.mu.grad, g.mu, rtol=0, atol=1e-10)
    torch.testing.assert_close(-pol.sigma.grad, g.sigma, rtol=0, atol=1e-10)
    loo = reinforce_gradient(a, f, mu, sigma, r, reinforce_optimal_baseline(a, f, mu, sigma, r, leave_one_out=True))
    assert (loo.mu - g.mu).abs().max() > 1e-6  # the test can tell the two apart
    assert loss.weighting == "none" and loss.leave_one_out is False


# -- RewardWeightedRegression ---------------------------------------------------------------------------


def test_rwr_option_errors_name_the_field_and_value(gen):
    """rwr.RewardWeightedRegression.__init____mutmut_19, _23, _33 (the messages dropped), _21
    (β = 0 accepted: β > 0 is the temperature of the exponential weights) and set_keys__mutmut_5
    (the class named as NoneType)."""
    pol = gaussian_policy(gen)
    with pytest.raises(ValueError, match=r"^transform must be 'shift', 'exp' or 'none'; got 'square'$"):
        RewardWeightedRegression(pol, transform="square")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^beta must be > 0; got 0\.0$"):
        RewardWeightedRegression(pol, transform="exp", beta=0.0)
    with pytest.raises(ValueError, match=r"^ridge must be ≥ 0; got -1\.0$"):
        RewardWeightedRegression(pol, ridge=-1.0)
    accepted = (r"\['action', 'action_sq', 'features', 'features_action', 'features_gram', 'iteration', 'length', "
                r"'returns', 'sample_log_prob'\]")
    with pytest.raises(ValueError, match=rf"^'rewards' is not a key of RewardWeightedRegression; accepted: {accepted}$"):
        RewardWeightedRegression(pol).set_keys(rewards="x")


@pytest.mark.parametrize("beta,ridge", [(0.5, 1e-6), (10.0, 0.0)])
def test_rwr_accepts_a_small_beta_and_ridge_zero_and_uses_them(gen, beta, ridge):
    """rwr.RewardWeightedRegression.__init____mutmut_22 (β > 1 required instead of > 0) and _31
    (ridge > 0 required instead of ≥ 0): β = 0.5 and ridge = 0 are accepted, and the step writes
    the M-step of rwr_update with the exponential weights of that β and that ridge."""
    pol = gaussian_policy(gen)
    td = gaussian_records(gen, pol)
    upd = RewardWeightedRegression(pol, weighting="naive", transform="exp", beta=beta, ridge=ridge)
    upd.step(td)
    log_u, _ = rwr_return_log_weights(td["return"], "exp", beta)
    mu, sigma = rwr_update(td["action"], td["features"], log_u, ridge)
    torch.testing.assert_close(pol.mu.detach(), mu, rtol=0, atol=1e-12)
    torch.testing.assert_close(pol.sigma.detach(), sigma.clamp_min(pol.sigma_floor), rtol=0, atol=1e-12)
