"""Tests written for mutants of ``pgpe_rl.estimators.updates`` that survived the mutation run
(``docs/testing.md``): two trial dims (where dim +1 and dim −1 differ), the boundaries of each
option's range, ties, and the error messages. The mutants each test kills are named in its
docstring (mutmut's names)."""

from __future__ import annotations

import math

import pytest
import torch

from pgpe_rl.estimators.updates import (
    adaptive_step,
    bound_relative_change,
    fisher_normalized_step,
    keep_best_search,
    normalized_step_size,
    plateau_tau_growth,
    stagnation_restart,
)

D64 = torch.float64
B = (2, 3)  # two trial dims: a reduction or an unsqueeze at dim +1 instead of −1 shows
D = 4


def _rand(gen, *shape):
    return torch.randn(*shape, generator=gen, dtype=D64)


@pytest.mark.parametrize("fn", ["normalized_step_size", "fisher_normalized_step"])
def test_a_zero_step_constant_is_refused_naming_it(fn):
    """normalized_step_size__mutmut_2, _4 and fisher_normalized_step__mutmut_2, _4 (c = 0 accepted;
    the message lost)."""
    tau = torch.ones(D, dtype=D64)
    call = {
        "normalized_step_size": lambda c: normalized_step_size(torch.ones(()), c),
        "fisher_normalized_step": lambda c: fisher_normalized_step(tau, tau, tau, c),
    }[fn]
    with pytest.raises(ValueError, match=r"^step constant c must be > 0; got 0\.0$"):
        call(0.0)
    assert torch.isfinite(torch.as_tensor(call(1e-300)[0] if fn == "fisher_normalized_step" else call(1e-300))).all()


def test_a_zero_relative_change_is_refused_naming_it():
    """bound_relative_change__mutmut_2, _4."""
    x = torch.ones(3, dtype=D64)
    with pytest.raises(ValueError, match=r"^max_change must be > 0; got 0\.0$"):
        bound_relative_change(x, x, 0.0)
    out = bound_relative_change(torch.tensor([0.0, 1.0, 9.0], dtype=D64), x, 0.25)
    assert out.tolist() == [0.75, 1.0, 1.25]


def test_adaptive_step_floors_tau_at_the_given_floor_and_names_a_non_finite_gradient(gen):
    """adaptive_step__mutmut_46 (the caller's floor ignored: the default 0.05 used) and _14 (the
    message garbled)."""
    eta, tau = _rand(gen, *B, D), torch.full((*B, D), 0.3, dtype=D64)
    g_tau = torch.full((*B, D), -10.0, dtype=D64)  # a step that would take τ below both floors
    _, new_tau, clamped = adaptive_step(eta, tau, torch.zeros_like(eta), g_tau, c=1.0, tau_floor=0.2)
    assert torch.equal(new_tau, torch.full_like(tau, 0.2))
    assert clamped.tolist() == [[D] * 3] * 2
    bad = g_tau.clone()
    bad[1, 2, 0] = math.nan
    with pytest.raises(ValueError, match=r"^the gradient is not finite; refusing to update rho$"):
        adaptive_step(eta, tau, torch.zeros_like(eta), bad, c=1.0)
    with pytest.raises(ValueError, match=r"^the gradient is not finite; refusing to update rho$"):
        fisher_normalized_step(tau, bad, None, c=1.0)  # fisher_normalized_step__mutmut_25


def test_fisher_step_is_per_trial_over_two_trial_dims(gen):
    """fisher_normalized_step__mutmut_9, _18 (the Fisher norm summed over dim +1, a trial dim,
    instead of over the d coordinates): each trial's step has Fisher length c."""
    tau = 0.5 + torch.rand(*B, D, generator=gen, dtype=D64)
    g_eta, g_tau = _rand(gen, *B, D), _rand(gen, *B, D)
    d_eta, d_tau = fisher_normalized_step(tau, g_eta, g_tau, c=0.3)
    length = ((d_eta / tau).square().sum(-1) + (2.0 * (d_tau / tau).square()).sum(-1)).sqrt()
    torch.testing.assert_close(length, torch.full(B, 0.3, dtype=D64), rtol=1e-12, atol=0)
    d_eta, none = fisher_normalized_step(tau, g_eta, None, c=0.3)
    assert none is None
    torch.testing.assert_close((d_eta / tau).square().sum(-1).sqrt(), torch.full(B, 0.3, dtype=D64), rtol=1e-12, atol=0)


def test_plateau_growth_over_two_trial_dims_and_a_cap_below_one(gen):
    """plateau_tau_growth__mutmut_13, _36 (the plateau over dim +1; its unsqueeze at dim +1), _6,
    _7, _8 (τ_max = 0 accepted, τ_max in (0, 1] refused, the message lost)."""
    tau = torch.full((*B, D), 0.2, dtype=D64)
    returns = _rand(gen, *B, 5)
    returns[0, 1] = 7.0  # one trial on a plateau
    new, plateau = plateau_tau_growth(tau, returns, growth=2.0, tau_max=0.5)
    expected = torch.zeros(B, dtype=torch.bool)
    expected[0, 1] = True
    assert torch.equal(plateau, expected)
    assert torch.equal(new[0, 1], torch.full((D,), 0.4, dtype=D64))
    keep = ~expected
    assert torch.equal(new[keep], tau[keep])
    capped, _ = plateau_tau_growth(tau, returns, growth=4.0, tau_max=0.5)
    assert torch.equal(capped[0, 1], torch.full((D,), 0.5, dtype=D64))
    with pytest.raises(ValueError, match=r"^tau_max must be > 0; got 0\.0$"):
        plateau_tau_growth(tau, returns, growth=2.0, tau_max=0.0)


def test_restart_over_two_trial_dims_with_patience_one(gen):
    """stagnation_restart__mutmut_2, _3 (patience 1 refused), _6, _8 (τ_restart = 0 accepted, the
    message lost), _11 (the best over dim +1), _49 (the restart's unsqueeze at dim +1)."""
    tau = torch.full((*B, D), 0.1, dtype=D64)
    best = torch.zeros(B, dtype=D64)
    stale = torch.zeros(B, dtype=torch.int64)
    returns = -torch.rand(*B, 5, generator=gen, dtype=D64)  # no trial beats its best of 0 ...
    returns[1, 0, 3] = 2.0  # ... but this one
    new_tau, new_best, new_stale, restarted = stagnation_restart(tau, best, stale, returns, patience=1, tau_restart=0.7)
    expected = torch.ones(B, dtype=torch.bool)
    expected[1, 0] = False
    assert torch.equal(restarted, expected)
    assert torch.equal(new_best, torch.maximum(best, returns.amax(-1)))
    assert new_best[1, 0].item() == 2.0
    assert torch.equal(new_tau[expected], torch.full((5, D), 0.7, dtype=D64))
    assert torch.equal(new_tau[1, 0], tau[1, 0])
    assert new_stale.tolist() == [[0, 0, 0], [0, 0, 0]]
    with pytest.raises(ValueError, match=r"^the restart τ must be > 0; got 0\.0$"):
        stagnation_restart(tau, best, stale, returns, patience=1, tau_restart=0.0)
    with pytest.raises(ValueError, match=r"restart patience must be ≥ 1; got 0"):
        stagnation_restart(tau, best, stale, returns, patience=0, tau_restart=0.7)


def test_keep_best_keeps_the_incumbent_on_a_tie_over_two_trial_dims(gen):
    """keep_best_search__mutmut_5 (a tie replaces the incumbent), _19, _28 (the unsqueeze at dim
    +1)."""
    inc = (torch.zeros(B, dtype=D64), _rand(gen, *B, D), _rand(gen, *B, D))
    score = torch.zeros(B, dtype=D64)
    score[0, 2] = 1.0
    cand = (score, _rand(gen, *B, D), _rand(gen, *B, D))
    ended = torch.ones(B, dtype=torch.bool)
    new_score, new_eta, new_tau = keep_best_search(inc, cand, ended)
    take = torch.zeros(B, dtype=torch.bool)
    take[0, 2] = True
    assert torch.equal(new_score, torch.where(take, score, inc[0]))
    assert torch.equal(new_eta[take], cand[1][take]) and torch.equal(new_eta[~take], inc[1][~take])
    assert torch.equal(new_tau[take], cand[2][take]) and torch.equal(new_tau[~take], inc[2][~take])
