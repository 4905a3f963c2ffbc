"""The thesis' update rule ε = c/‖∇ρĴ‖ with the τ floor, and its torch.optim form; the rules of the
loop's options (plateau growth, restarts, the best search). The options in training are tested in
tests/training/test_options.py."""

from __future__ import annotations

import math

import pytest
import torch

from pgpe_rl.distributions import GaussianHyperPolicy
from pgpe_rl.estimators import adaptive_step, clamp_tau, normalized_step_size
from pgpe_rl.optim import NormalizedGradientAscent

D64 = torch.float64


def test_adaptive_step_has_length_c_in_rho_space(gen):
    eta, tau = torch.randn(4, 3, generator=gen, dtype=D64), 1 + torch.rand(4, 3, generator=gen, dtype=D64)
    g_eta, g_tau = torch.randn(4, 3, generator=gen, dtype=D64), 0.1 * torch.randn(4, 3, generator=gen, dtype=D64)
    e2, t2, clamped = adaptive_step(eta, tau, g_eta, g_tau, c=0.1)
    step = torch.cat([e2 - eta, t2 - tau], -1)
    torch.testing.assert_close(step.norm(dim=-1), torch.full((4,), 0.1, dtype=D64), rtol=1e-12, atol=0)
    cos = torch.nn.functional.cosine_similarity(step, torch.cat([g_eta, g_tau], -1), dim=-1)
    torch.testing.assert_close(cos, torch.ones(4, dtype=D64), rtol=1e-12, atol=0)
    assert torch.equal(clamped, torch.zeros(4, dtype=torch.long))


def test_zero_gradient_leaves_rho_unchanged_bit_for_bit():
    eta = torch.tensor([[-0.0, 1.5], [0.3, -2.0]])
    tau = torch.tensor([[1.0, 0.2], [0.7, 0.06]])
    zero = torch.zeros_like(eta)
    g_eta = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    e2, t2, _ = adaptive_step(eta, tau, torch.where(torch.tensor([[True], [False]]), zero, g_eta), zero, c=1.0)
    assert torch.equal(e2[0], eta[0]) and torch.equal(t2[0], tau[0])
    assert torch.signbit(e2[0, 0])  # even −0.0 stays −0.0
    assert not torch.equal(e2[1], eta[1])
    assert normalized_step_size(torch.tensor([0.0, 2.0]), 1.0).tolist() == [0.0, 0.5]


def test_tau_floor_clamps_and_counts():
    tau, n = clamp_tau(torch.tensor([[0.01, 0.5, -0.2], [0.05, 0.049, 1.0]]), 0.05)
    assert torch.equal(tau, torch.tensor([[0.05, 0.5, 0.05], [0.05, 0.05, 1.0]]))
    assert n.tolist() == [2, 1]
    eta, tau2, clamped = adaptive_step(torch.zeros(1, 1), torch.tensor([[0.1]]), torch.zeros(1, 1), torch.tensor([[-1.0]]), c=1.0)
    assert tau2.item() == pytest.approx(0.05) and clamped.item() == 1
    with pytest.raises(ValueError, match="tau floor"):
        clamp_tau(tau, 0.0)


def test_non_finite_gradient_is_refused():
    with pytest.raises(ValueError, match="not finite"):
        adaptive_step(torch.zeros(2), torch.ones(2), torch.tensor([float("nan"), 0.0]), torch.zeros(2), c=1.0)


def test_optimizer_matches_the_pure_rule_per_trial(gen):
    hp = GaussianHyperPolicy(torch.randn(3, 4, generator=gen, dtype=D64), 0.8)
    g_eta, g_tau = torch.randn(3, 4, generator=gen, dtype=D64), torch.randn(3, 4, generator=gen, dtype=D64)
    g_eta[1] = 0.0
    g_tau[1] = 0.0
    ref = adaptive_step(hp.eta.detach(), hp.tau.detach(), g_eta, g_tau, c=0.3)
    opt = NormalizedGradientAscent([hp.eta, hp.tau], lr=0.3, trial_dims=1)
    hp.eta.grad, hp.tau.grad = -g_eta, -g_tau  # the loss gradient is −∇ρĴ
    before = hp.eta.detach().clone()
    opt.step()
    hp.clamp_tau_()
    torch.testing.assert_close(hp.eta.detach(), ref[0], rtol=0, atol=1e-15)
    torch.testing.assert_close(hp.tau.detach(), ref[1], rtol=0, atol=1e-15)
    assert torch.equal(hp.eta.detach()[1], before[1])


def test_optimizer_validates_arguments():
    p = torch.nn.Parameter(torch.zeros(2))
    with pytest.raises(ValueError, match="lr"):
        NormalizedGradientAscent([p], lr=0.0)
    with pytest.raises(ValueError, match="trial_dims"):
        NormalizedGradientAscent([p], lr=1.0, trial_dims=-1)


def test_bound_relative_change():
    from pgpe_rl.estimators import bound_relative_change

    old = torch.tensor([1.0, 1.0, 2.0, 0.5])
    new = torch.tensor([1.5, 0.1, 2.1, -1.0])
    assert torch.allclose(bound_relative_change(new, old, 0.2), torch.tensor([1.2, 0.8, 2.1, 0.4]))
    hp = GaussianHyperPolicy(torch.zeros(4), 1.0)
    with torch.no_grad():
        hp.tau.copy_(torch.tensor([0.01, 3.0, 1.1, 0.9]))
    hp.clamp_tau_(previous=torch.ones(4), max_change=0.2)
    assert torch.allclose(hp.tau.detach(), torch.tensor([0.8, 1.2, 1.1, 0.9]))


def _clipup_reference(grads, lr, momentum, max_speed):
    """evotorch's ClipUp on the ascent direction, one trial: v = clip(m v + lr ĝ/‖ĝ‖, s)."""
    v = torch.zeros_like(grads[0])
    xs = [torch.zeros_like(grads[0])]
    for g in grads:
        v = momentum * v + lr * g / g.norm()
        if v.norm() > max_speed:
            v = v * (max_speed / v.norm())
        xs.append(xs[-1] + v)
    return xs[1:]


def test_clipup_matches_the_reference_per_trial(gen):
    from pgpe_rl.optim import ClipUp

    p = torch.nn.Parameter(torch.zeros(2, 3, dtype=D64))
    opt = ClipUp([p], lr=0.1, momentum=0.9, max_speed=0.25, trial_dims=1)
    ascent = [torch.randn(2, 3, generator=gen, dtype=D64) for _ in range(6)]
    for g in ascent:
        p.grad = -g  # the loss gradient is −∇J
        opt.step()
    for m in range(2):
        ref = _clipup_reference([g[m] for g in ascent], 0.1, 0.9, 0.25)[-1]
        torch.testing.assert_close(p.detach()[m], ref, rtol=0, atol=1e-12)
    # the speed cap holds
    assert opt.state[p]["velocity"].norm(dim=-1).max() <= 0.25 + 1e-12
    # by default one trial: a parameter without trial dims
    q = torch.nn.Parameter(torch.zeros(3, dtype=D64))
    single = ClipUp([q], lr=0.1, momentum=0.9, max_speed=0.25)
    for g in ascent:
        q.grad = -g[1]
        single.step()
    torch.testing.assert_close(q.detach(), p.detach()[1], rtol=0, atol=1e-15)


def test_clipup_zero_gradient_only_decays_the_velocity():
    from pgpe_rl.optim import ClipUp

    p = torch.nn.Parameter(torch.zeros(1, 2, dtype=D64))
    opt = ClipUp([p], lr=0.1, momentum=0.5, trial_dims=1)
    p.grad = torch.tensor([[-1.0, 0.0]], dtype=D64)
    opt.step()
    x1 = p.detach().clone()
    p.grad = torch.zeros(1, 2, dtype=D64)
    opt.step()
    torch.testing.assert_close(p.detach() - x1, 0.5 * x1, rtol=0, atol=1e-15)


def _gaussian_kl(eta, tau, eta2, tau2):
    """KL(N(η, diag τ²) ‖ N(η₂, diag τ₂²)), closed form, summed over coordinates."""
    return (torch.log(tau2 / tau) + (tau.square() + (eta - eta2).square()) / (2 * tau2.square()) - 0.5).sum(-1)


def test_fisher_normalized_step_moves_p_by_kl_c_squared_over_two(gen):
    from pgpe_rl.estimators import fisher_normalized_step, natural_gradient_scale

    eta = torch.randn(5, 4, generator=gen, dtype=D64)
    tau = 0.2 + 3 * torch.rand(5, 4, generator=gen, dtype=D64)  # scales differ 15-fold
    g_eta, g_tau = torch.randn(5, 4, generator=gen, dtype=D64), torch.randn(5, 4, generator=gen, dtype=D64)
    for c in (1e-2, 1e-3):
        d_eta, d_tau = fisher_normalized_step(tau, g_eta, g_tau, c)
        kl = _gaussian_kl(eta, tau, eta + d_eta, tau + d_tau)
        torch.testing.assert_close(kl / (c * c / 2), torch.ones(5, dtype=D64), rtol=5 * c, atol=0)  # O(c³)
    # exactly length c in the Fisher metric diag(1/τ², 2/τ²), along the natural gradient
    fisher_norm = torch.sqrt((d_eta.square() / tau.square()).sum(-1) + (2 * d_tau.square() / tau.square()).sum(-1))
    torch.testing.assert_close(fisher_norm, torch.full((5,), 1e-3, dtype=D64), rtol=1e-12, atol=0)
    s_eta, s_tau = natural_gradient_scale(tau)
    nat = torch.cat([s_eta * g_eta, s_tau * g_tau], -1)
    cos = torch.nn.functional.cosine_similarity(torch.cat([d_eta, d_tau], -1), nat, dim=-1)
    torch.testing.assert_close(cos, torch.ones(5, dtype=D64), rtol=1e-12, atol=0)


def test_fisher_normalized_step_of_eta_alone_and_at_zero_gradient(gen):
    from pgpe_rl.estimators import fisher_normalized_step

    tau = torch.tensor([[0.5, 2.0], [1.0, 1.0]], dtype=D64)
    g = torch.tensor([[1.0, 1.0], [0.0, 0.0]], dtype=D64)
    d_eta, d_tau = fisher_normalized_step(tau, g, None, 0.3)
    assert d_tau is None
    # Δη = c τ² g / ‖τ g‖: (0.25, 4) · 0.3 / √(0.25 + 4)
    torch.testing.assert_close(d_eta[0], torch.tensor([0.25, 4.0], dtype=D64) * 0.3 / 4.25**0.5, rtol=1e-14, atol=0)
    assert torch.equal(d_eta[1], torch.zeros(2, dtype=D64))  # no step, no NaN
    with pytest.raises(ValueError, match="not finite"):
        fisher_normalized_step(tau, torch.full_like(g, float("inf")), None, 0.3)


@pytest.mark.parametrize("step_tau", [True, False])
def test_fisher_normalized_optimizer_matches_the_pure_step(gen, step_tau):
    from pgpe_rl.estimators import fisher_normalized_step
    from pgpe_rl.optim import FisherNormalizedAscent

    hp = GaussianHyperPolicy(torch.randn(3, 4, generator=gen, dtype=D64), 0.5 + torch.rand(3, 4, generator=gen, dtype=D64))
    g_eta, g_tau = torch.randn(3, 4, generator=gen, dtype=D64), torch.randn(3, 4, generator=gen, dtype=D64)
    eta0, tau0 = hp.eta.detach().clone(), hp.tau.detach().clone()
    d_eta, d_tau = fisher_normalized_step(tau0, g_eta, g_tau if step_tau else None, 0.7)
    opt = FisherNormalizedAscent(hp.eta, hp.tau, lr=0.7, trial_dims=1, step_tau=step_tau)
    hp.eta.grad, hp.tau.grad = -g_eta, -g_tau  # the loss gradient is −∇ρĴ
    opt.step()
    torch.testing.assert_close(hp.eta.detach(), eta0 + d_eta, rtol=0, atol=1e-15)
    torch.testing.assert_close(hp.tau.detach(), tau0 + d_tau if step_tau else tau0, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="trial_dims"):
        FisherNormalizedAscent(hp.eta, hp.tau, lr=0.7, trial_dims=0)
    # by default one trial: ρ without trial dims steps as trial 2 of the batch did
    one = GaussianHyperPolicy(eta0[2].clone(), tau0[2].clone())
    single = FisherNormalizedAscent(one.eta, one.tau, lr=0.7, step_tau=step_tau)
    one.eta.grad, one.tau.grad = -g_eta[2], -g_tau[2]
    single.step()
    torch.testing.assert_close(one.eta.detach(), hp.eta.detach()[2], rtol=0, atol=1e-15)
    torch.testing.assert_close(one.tau.detach(), hp.tau.detach()[2], rtol=0, atol=1e-15)


def test_plateau_tau_growth_widens_only_where_every_return_is_equal():
    from pgpe_rl.estimators import plateau_tau_growth

    tau = torch.tensor([[1.0, 3.0, 9.0], [1.0, 3.0, 9.0]], dtype=D64)
    returns = torch.tensor([[-17.43] * 4, [-17.43, -17.43, -9.0, -17.43]], dtype=D64)
    out, plateau = plateau_tau_growth(tau, returns, growth=2.0, tau_max=4.0)
    assert plateau.tolist() == [True, False]
    # ×2, capped at 4, and a τ already above the cap is never lowered
    assert torch.equal(out[0], torch.tensor([2.0, 4.0, 9.0], dtype=D64))
    assert torch.equal(out[1], tau[1])
    with pytest.raises(ValueError, match="growth"):
        plateau_tau_growth(tau, returns, growth=1.0, tau_max=4.0)


def test_plateau_tau_growth_with_low_widens_a_plateau_at_the_low_only():
    """Equal returns at the lowest the trial has sampled (mountain car's floor) widen τ; equal
    returns above it (a return cap the search climbed to) do not."""
    from pgpe_rl.estimators import plateau_tau_growth

    tau = torch.ones(3, 2, dtype=D64)
    returns = torch.tensor([[-17.43] * 3, [1000.0] * 3, [1000.0, 990.0, 1000.0]], dtype=D64)
    low = torch.tensor([-17.43, 25.0, 25.0], dtype=D64)
    out, plateau = plateau_tau_growth(tau, returns, growth=2.0, tau_max=4.0, low=low)
    assert plateau.tolist() == [True, False, False]
    assert torch.equal(out, torch.tensor([[2.0, 2.0], [1.0, 1.0], [1.0, 1.0]], dtype=D64))
    assert plateau_tau_growth(tau, returns, growth=2.0, tau_max=4.0)[1].tolist() == [True, True, False]  # without low


def test_stagnation_restart_with_low_takes_a_return_to_a_best_above_the_low_as_a_rise():
    """Trial 0 sits on a cap it climbed to (its best 1000 sampled again, its low 25): never stale.
    Trial 1 never left its floor (best = low = −17.43): restarts after patience iterations, as
    without ``low``. Trial 2 falls below its best: stale as before."""
    from pgpe_rl.estimators import stagnation_restart

    tau = torch.full((3, 1), 0.05, dtype=D64)
    best = torch.tensor([1000.0, -17.43, 50.0], dtype=D64)
    low = torch.tensor([25.0, -17.43, 10.0], dtype=D64)
    stale = torch.zeros(3, dtype=torch.int64)
    r = torch.tensor([[1000.0, 400.0], [-17.43, -17.43], [40.0, 20.0]], dtype=D64)
    restarts = []
    for _ in range(2):
        tau, best, stale, restarted = stagnation_restart(tau, best, stale, r, patience=2, tau_restart=1.0, low=low)
        restarts.append(restarted.tolist())
    assert restarts == [[False, False, False], [False, True, True]]
    assert tau[:, 0].tolist() == [0.05, 1.0, 1.0]
    *_, plain = stagnation_restart(torch.full((3, 1), 0.05, dtype=D64), torch.tensor([1000.0, -17.43, 50.0], dtype=D64),
                                   torch.ones(3, dtype=torch.int64), r, patience=2, tau_restart=1.0)
    assert plain.tolist() == [True, True, True]  # without low a tie is no rise


def test_stagnation_restart_widens_tau_after_patience_iterations_without_a_new_best():
    from pgpe_rl.estimators import stagnation_restart

    tau = torch.tensor([[0.05, 2.0], [0.05, 0.05]], dtype=D64)
    best = torch.full((2,), -math.inf, dtype=D64)
    stale = torch.zeros(2, dtype=torch.int64)
    # trial 0 improves every time; trial 1 never beats its first iteration
    seq = [torch.tensor([[1.0, 0.0], [5.0, 4.0]], dtype=D64), torch.tensor([[2.0, 0.0], [5.0, 1.0]], dtype=D64),
           torch.tensor([[3.0, 0.0], [4.0, 4.9]], dtype=D64)]
    restarts = []
    for r in seq:
        tau, best, stale, restarted = stagnation_restart(tau, best, stale, r, patience=2, tau_restart=1.0)
        restarts.append(restarted.tolist())
    assert restarts == [[False, False], [False, False], [False, True]]  # trial 1: 2 iterations without a new best
    assert best.tolist() == [3.0, 5.0] and stale.tolist() == [0, 0]
    assert torch.equal(tau[0], torch.tensor([0.05, 2.0], dtype=D64))  # untouched, bit for bit
    assert torch.equal(tau[1], torch.tensor([1.0, 1.0], dtype=D64))  # max(τ, τ_restart)
    with pytest.raises(ValueError, match="patience"):
        stagnation_restart(tau, best, stale, seq[0], patience=0, tau_restart=1.0)


def test_stagnation_restart_widens_to_a_tau_per_coordinate():
    """env.tau0_action_fraction's τ₀ is one value per coordinate: a restart widens each
    coordinate to its own, τ ← max(τ, τ₀) elementwise, only in the trial that restarts."""
    from pgpe_rl.estimators import stagnation_restart

    tau = torch.tensor([[0.05, 0.5, 0.05], [0.05, 0.05, 0.05]], dtype=D64)
    tau0 = torch.tensor([0.3, 0.2, 0.1], dtype=D64)
    best, stale = torch.tensor([5.0, 0.0], dtype=D64), torch.tensor([0, 0])
    returns = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=D64)  # trial 0 below its best, trial 1 rises
    out, _, stale, restarted = stagnation_restart(tau, best, stale, returns, patience=1, tau_restart=tau0)
    assert restarted.tolist() == [True, False]
    assert out.tolist() == [[0.3, 0.5, 0.1], [0.05, 0.05, 0.05]]
    with pytest.raises(ValueError, match="the restart τ must be > 0"):
        stagnation_restart(tau, best, stale, returns, patience=1, tau_restart=torch.tensor([0.3, 0.0, 0.1], dtype=D64))


def test_stagnation_restart_not_allowed_keeps_tau_and_counts_on():
    from pgpe_rl.estimators import stagnation_restart

    tau = torch.tensor([[0.05, 2.0], [0.05, 0.05]], dtype=D64)
    best, stale = torch.tensor([1.0, 5.0], dtype=D64), torch.tensor([0, 1])
    r = torch.tensor([[2.0, 0.0], [4.0, 4.9]], dtype=D64)
    new_tau, new_best, new_stale, restarted = stagnation_restart(tau, best, stale, r, patience=2, tau_restart=1.0,
                                                                 reset_best=True, allow=False)
    assert restarted.tolist() == [False, False] and torch.equal(new_tau, tau)
    assert new_best.tolist() == [2.0, 5.0] and new_stale.tolist() == [0, 2]  # trial 1 stays due
    *_, due = stagnation_restart(tau, best, stale, r, patience=2, tau_restart=1.0)
    assert due.tolist() == [False, True]


def test_stagnation_restart_with_reset_best_judges_a_new_search_by_its_own_best():
    from pgpe_rl.estimators import stagnation_restart

    tau = torch.full((2, 1), 0.05, dtype=D64)
    best = torch.tensor([5.0, 5.0], dtype=D64)
    stale = torch.tensor([1, 1])
    r = torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=D64)  # neither beats 5: both reach patience 2
    _, b_keep, _, restarted = stagnation_restart(tau, best, stale, r, patience=2, tau_restart=1.0)
    _, b_reset, s_reset, restarted2 = stagnation_restart(tau, best, stale, r, patience=2, tau_restart=1.0, reset_best=True)
    assert restarted.tolist() == restarted2.tolist() == [True, True]
    assert b_keep.tolist() == [5.0, 5.0] and b_reset.tolist() == [-math.inf, -math.inf]
    # the new search's first iteration is an improvement on its own (−∞) best, not a stale step
    # against the old search's 5
    _, b_next, s_next, again = stagnation_restart(tau, b_reset, s_reset, r - 3.0, patience=2, tau_restart=1.0, reset_best=True)
    assert b_next.tolist() == [-2.0, -2.0] and s_next.tolist() == [0, 0] and not again.any()
    _, _, s_old, _ = stagnation_restart(tau, b_keep, s_reset, r - 3.0, patience=2, tau_restart=1.0)
    assert s_old.tolist() == [1, 1]  # without the reset it counts as stale


def test_keep_best_search_takes_a_better_ended_search_only():
    from pgpe_rl.estimators import keep_best_search

    inc = (torch.tensor([-1.0, -1.0, -math.inf], dtype=D64), torch.zeros(3, 2, dtype=D64), torch.ones(3, 2, dtype=D64))
    cand = (torch.tensor([0.0, -2.0, -5.0], dtype=D64), torch.full((3, 2), 7.0, dtype=D64), torch.full((3, 2), 0.1, dtype=D64))
    ended = torch.tensor([True, True, True])
    score, eta, tau = keep_best_search(inc, cand, ended)
    assert score.tolist() == [0.0, -1.0, -5.0]  # trial 1's search was worse: the incumbent stays
    assert torch.equal(eta[1], inc[1][1]) and torch.equal(tau[1], inc[2][1])
    assert torch.equal(eta[0], cand[1][0]) and torch.equal(tau[2], cand[2][2])
    # a search that has not ended never becomes the incumbent, however good
    score2, eta2, _ = keep_best_search(inc, cand, torch.tensor([False, False, False]))
    assert torch.equal(score2, inc[0]) and torch.equal(eta2, inc[1])
