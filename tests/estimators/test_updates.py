"""The thesis' update rule ε = c/‖∇ρĴ‖ with the τ floor, and its torch.optim form; the rules of the
loop's options (plateau growth, restarts, the best search). The options in training are tested in
tests/training/test_options.py."""

from __future__ import annotations

import copy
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
    # a NaN τ (NaN < floor is False) passed the floor unclamped and uncounted before session 44
    with pytest.raises(ValueError, match=r"tau is NaN at index \(1, 2\) \(shape \(2, 3\)\)"):
        clamp_tau(torch.tensor([[0.5, 0.5, 0.5], [0.5, 0.5, float("nan")]]), 0.05)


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


@pytest.mark.parametrize("name", ["NormalizedGradientAscent", "ClipUp"])
def test_trial_dims_must_leave_each_parameter_dims_of_its_own(name):
    """trial_dims ≥ the parameter's ndim made every coordinate a trial of its own, each moving by
    the whole step (a sign step, without an error) before session 41; ClipUp took a negative one."""
    import pgpe_rl.optim as optim

    cls = getattr(optim, name)
    p = torch.nn.Parameter(torch.zeros(2, 3))
    for k in (2, 3):
        with pytest.raises(ValueError, match=rf"trial_dims={k} leaves no dims of a parameter of shape \(2, 3\)"):
            cls([p], trial_dims=k)
    for k in (-1, 1.5, True):
        with pytest.raises(ValueError, match=r"trial_dims must be ≥ 0 \(an int\); got"):
            cls([p], trial_dims=k)
    opt = cls([p], lr=0.1, trial_dims=1)  # one norm per row: each row moves by 0.1
    p.grad = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, -2.0]])
    opt.step()
    torch.testing.assert_close(torch.linalg.vector_norm(p.detach(), dim=-1), torch.full((2,), 0.1))
    q = torch.nn.Parameter(torch.zeros(2))  # a group added later is checked at its first step
    opt.add_param_group({"params": [q], "trial_dims": 1})
    q.grad = torch.ones(2)
    with pytest.raises(ValueError, match=r"trial_dims=1 leaves no dims of a parameter of shape \(2,\)"):
        opt.step()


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
    # the default is η's batch (it was 0, refused for this η, before session 42): the same step
    again = GaussianHyperPolicy(eta0.clone(), tau0.clone())
    default = FisherNormalizedAscent(again.eta, again.tau, lr=0.7, step_tau=step_tau)
    again.eta.grad, again.tau.grad = -g_eta, -g_tau
    default.step()
    assert torch.equal(again.eta.detach(), hp.eta.detach()) and torch.equal(again.tau.detach(), hp.tau.detach())
    # by default one trial: ρ without trial dims steps as trial 2 of the batch did
    one = GaussianHyperPolicy(eta0[2].clone(), tau0[2].clone())
    single = FisherNormalizedAscent(one.eta, one.tau, lr=0.7, step_tau=step_tau)
    one.eta.grad, one.tau.grad = -g_eta[2], -g_tau[2]
    single.step()
    torch.testing.assert_close(one.eta.detach(), hp.eta.detach()[2], rtol=0, atol=1e-15)
    torch.testing.assert_close(one.tau.detach(), hp.tau.detach()[2], rtol=0, atol=1e-15)


def test_a_separate_tau_step_gives_each_block_its_own_fisher_length(gen):
    """separate_tau: Δη and Δτ each have Fisher length c (Σ Δη²/τ² = c², Σ 2Δτ²/τ² = c²), each along
    its block of the natural gradient; a block whose gradient is 0 does not step (no NaN) and
    leaves the other's step whole; the optimizer takes the same step."""
    from pgpe_rl.estimators import fisher_normalized_step, natural_gradient_scale
    from pgpe_rl.optim import FisherNormalizedAscent

    tau = 0.2 + 3 * torch.rand(5, 4, generator=gen, dtype=D64)
    g_eta, g_tau = torch.randn(5, 4, generator=gen, dtype=D64), torch.randn(5, 4, generator=gen, dtype=D64)
    g_tau[3] = 0.0
    d_eta, d_tau = fisher_normalized_step(tau, g_eta, g_tau, 0.3, separate_tau=True)
    len_eta = (d_eta.square() / tau.square()).sum(-1).sqrt()
    len_tau = (2 * d_tau.square() / tau.square()).sum(-1).sqrt()
    torch.testing.assert_close(len_eta, torch.full((5,), 0.3, dtype=D64), rtol=1e-12, atol=0)
    torch.testing.assert_close(len_tau[[0, 1, 2, 4]], torch.full((4,), 0.3, dtype=D64), rtol=1e-12, atol=0)
    assert torch.equal(d_tau[3], torch.zeros(4, dtype=D64))
    s_eta, s_tau = natural_gradient_scale(tau)
    for d, g in ((d_eta, s_eta * g_eta), (d_tau[[0, 1, 2, 4]], (s_tau * g_tau)[[0, 1, 2, 4]])):
        cos = torch.nn.functional.cosine_similarity(d, g, dim=-1)
        torch.testing.assert_close(cos, torch.ones(len(d), dtype=D64), rtol=1e-12, atol=0)
    # η's step alone is that of a step of η alone; the joint step is shorter in η (it shares c)
    torch.testing.assert_close(d_eta, fisher_normalized_step(tau, g_eta, None, 0.3)[0], rtol=1e-14, atol=0)
    joint, _ = fisher_normalized_step(tau, g_eta, g_tau, 0.3)
    assert bool(((joint.square() / tau.square()).sum(-1).sqrt()[[0, 1, 2, 4]] < 0.3 - 1e-9).all())
    hp = GaussianHyperPolicy(torch.randn(5, 4, generator=gen, dtype=D64), tau.clone())
    eta0 = hp.eta.detach().clone()
    opt = FisherNormalizedAscent(hp.eta, hp.tau, lr=0.3, separate_tau=True)
    hp.eta.grad, hp.tau.grad = -g_eta, -g_tau
    opt.step()
    torch.testing.assert_close(hp.eta.detach(), eta0 + d_eta, rtol=0, atol=1e-15)
    torch.testing.assert_close(hp.tau.detach(), tau + d_tau, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="separate_tau gives τ a step of its own"):
        FisherNormalizedAscent(hp.eta, hp.tau, lr=0.3, separate_tau=True, average=0.5)


def _fisher_coordinates(tau, d_eta, d_tau):
    """A displacement of (η, τ) in the Fisher metric's own coordinates: F^½ Δρ = (Δη/τ, √2 Δτ/τ)."""
    return torch.cat([d_eta / tau, 2**0.5 * d_tau / tau], -1)


@pytest.mark.parametrize("with_tau", [True, False])
def test_averaged_fisher_step_at_beta_zero_is_the_fisher_step(gen, with_tau):
    from pgpe_rl.estimators import averaged_fisher_step, fisher_normalized_step

    tau = 0.2 + 3 * torch.rand(5, 4, generator=gen, dtype=D64)
    g_eta, g_tau = torch.randn(5, 4, generator=gen, dtype=D64), torch.randn(5, 4, generator=gen, dtype=D64)
    g_tau = g_tau if with_tau else None
    want = fisher_normalized_step(tau, g_eta, g_tau, 0.3)
    # whatever the previous average: β = 0 forgets it
    old = (torch.randn(5, 4, generator=gen, dtype=D64), torch.randn(5, 4, generator=gen, dtype=D64) if with_tau else None)
    for average in (None, old):
        d_eta, d_tau, _ = averaged_fisher_step(tau, g_eta, g_tau, 0.3, 0.0, average)
        torch.testing.assert_close(d_eta, want[0], rtol=1e-13, atol=1e-15)
        if with_tau:
            torch.testing.assert_close(d_tau, want[1], rtol=1e-13, atol=1e-15)
        else:
            assert d_tau is None


def test_averaged_fisher_step_goes_along_the_average_of_unit_directions_at_length_c(gen):
    """Two steps by hand: u = F^-½g/‖F^-½g‖ in the metric's coordinates, m₁ = u₁, m₂ = β m₁ + u₂, and
    each step is c·m/‖m‖ there (Fisher length c, so KL ≈ c²/2 as the unaveraged step)."""
    from pgpe_rl.estimators import averaged_fisher_step

    tau = 0.2 + 3 * torch.rand(3, 4, generator=gen, dtype=D64)
    g1 = (torch.randn(3, 4, generator=gen, dtype=D64), torch.randn(3, 4, generator=gen, dtype=D64))
    g2 = (torch.randn(3, 4, generator=gen, dtype=D64), torch.randn(3, 4, generator=gen, dtype=D64))

    def unit(g):
        u = torch.cat([tau * g[0], tau * g[1] / 2**0.5], -1)
        return u / u.norm(dim=-1, keepdim=True)

    beta, c = 0.8, 0.25
    d1_eta, d1_tau, m1 = averaged_fisher_step(tau, *g1, c, beta)
    torch.testing.assert_close(torch.cat(m1, -1), unit(g1), rtol=1e-13, atol=1e-15)
    torch.testing.assert_close(_fisher_coordinates(tau, d1_eta, d1_tau), c * unit(g1), rtol=1e-13, atol=1e-15)
    d2_eta, d2_tau, m2 = averaged_fisher_step(tau, *g2, c, beta, m1)
    m = beta * unit(g1) + unit(g2)
    torch.testing.assert_close(torch.cat(m2, -1), m, rtol=1e-13, atol=1e-15)
    step = _fisher_coordinates(tau, d2_eta, d2_tau)
    torch.testing.assert_close(step, c * m / m.norm(dim=-1, keepdim=True), rtol=1e-13, atol=1e-15)
    torch.testing.assert_close(step.norm(dim=-1), torch.full((3,), c, dtype=D64), rtol=1e-13, atol=0)
    # η alone: the average has no τ part, and Δη = c τ m_η/‖m_η‖
    d_eta, d_tau, (m_eta, m_tau) = averaged_fisher_step(tau, g1[0], None, c, beta, (m1[0], None))
    assert d_tau is None and m_tau is None
    u = tau * g1[0] / (tau * g1[0]).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(m_eta, beta * m1[0] + u, rtol=1e-13, atol=1e-15)
    torch.testing.assert_close(d_eta, c * tau * m_eta / m_eta.norm(dim=-1, keepdim=True), rtol=1e-13, atol=1e-15)


def test_averaged_fisher_step_keeps_what_noisy_directions_share(gen):
    """Monte Carlo, fixed seed: gradients g_k = s + ξ_k with a weak common part s (‖s‖ = 0.3) and
    noise ξ_k ~ N(0, I) in d = 100 coordinates (τ = 1, η alone), K = 40 steps of c = 0.1 from η = 0,
    R = 400 paths. Without the average each step's direction is mostly noise, so η drifts along s
    by about K c ‖s‖/√d; with β = 0.9 the average cancels part of the noise and keeps s. The mean
    drift along s must be larger by more than 10 standard errors of the difference, and both
    paths move exactly K c in the metric."""
    from pgpe_rl.estimators import averaged_fisher_step

    d, K, R, c = 100, 40, 400, 0.1
    tau = torch.ones(R, d, dtype=D64)
    s = torch.zeros(d, dtype=D64)
    s[0] = 0.3
    noise = torch.randn(K, R, d, generator=gen, dtype=D64)
    drift = {}
    for beta in (0.0, 0.9):
        eta, avg, length = torch.zeros(R, d, dtype=D64), None, torch.zeros(R, dtype=D64)
        for k in range(K):
            d_eta, _, (m, _) = averaged_fisher_step(tau, s + noise[k], None, c, beta, None if avg is None else (avg, None))
            avg = m
            eta = eta + d_eta
            length = length + d_eta.norm(dim=-1)
        torch.testing.assert_close(length, torch.full((R,), K * c, dtype=D64), rtol=1e-12, atol=0)
        drift[beta] = eta[:, 0]
    diff = drift[0.9] - drift[0.0]  # paired: the same noise
    se = diff.std() / R**0.5
    assert float(diff.mean()) > 10 * float(se), (float(diff.mean()), float(se))
    assert float(drift[0.9].mean()) > 2 * float(drift[0.0].mean()) > 0


def test_averaged_fisher_step_at_zero_gradient_and_bad_input(gen):
    from pgpe_rl.estimators import averaged_fisher_step

    tau = torch.ones(2, 3, dtype=D64)
    g = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=D64)
    old = (torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=D64), None)
    d_eta, _, (m, _) = averaged_fisher_step(tau, g, None, 0.5, 0.9, old)
    # trial 1 (g = 0): no step, its average kept; trial 0 steps along 0.9 e₂ + e₁
    assert torch.equal(d_eta[1], torch.zeros(3, dtype=D64)) and torch.equal(m[1], old[0][1])
    want = torch.tensor([1.0, 0.9, 0.0], dtype=D64)
    torch.testing.assert_close(d_eta[0], 0.5 * want / want.norm(), rtol=1e-14, atol=0)
    # a trial that has never moved has m = 0: no step, no NaN
    d_eta, _, (m, _) = averaged_fisher_step(tau, torch.zeros(2, 3, dtype=D64), None, 0.5, 0.9)
    assert torch.equal(d_eta, torch.zeros(2, 3, dtype=D64)) and torch.equal(m, torch.zeros(2, 3, dtype=D64))
    for beta in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="beta"):
            averaged_fisher_step(tau, g, None, 0.5, beta)
    with pytest.raises(ValueError, match="c must be > 0"):
        averaged_fisher_step(tau, g, None, 0.0, 0.5)
    with pytest.raises(ValueError, match="not finite"):
        averaged_fisher_step(tau, torch.full_like(g, float("nan")), None, 0.5, 0.5)
    with pytest.raises(ValueError, match="average must hold"):
        averaged_fisher_step(tau, g, None, 0.5, 0.5, (torch.zeros(2, 4, dtype=D64), None))
    with pytest.raises(ValueError, match="average must hold"):
        averaged_fisher_step(tau, g, g, 0.5, 0.5, (torch.zeros(2, 3, dtype=D64), None))


def test_fisher_optimizer_with_an_average_matches_the_pure_steps_and_resumes(gen):
    """FisherNormalizedAscent(average=β): three steps equal averaged_fisher_step's, the average
    is per trial (a trial steps as it would alone) and lives in the optimizer's state_dict (a new
    optimizer loading it after step 2 takes step 3 bit for bit)."""
    from pgpe_rl.estimators import averaged_fisher_step
    from pgpe_rl.optim import FisherNormalizedAscent

    hp = GaussianHyperPolicy(torch.randn(3, 4, generator=gen, dtype=D64), 0.5 + torch.rand(3, 4, generator=gen, dtype=D64))
    grads = [(torch.randn(3, 4, generator=gen, dtype=D64), torch.randn(3, 4, generator=gen, dtype=D64)) for _ in range(3)]
    eta, tau, avg = hp.eta.detach().clone(), hp.tau.detach().clone(), None
    opt = FisherNormalizedAscent(hp.eta, hp.tau, lr=0.4, trial_dims=1, average=0.7)
    saved = None
    for k, (g_eta, g_tau) in enumerate(grads):
        d_eta, d_tau, avg = averaged_fisher_step(tau, g_eta, g_tau, 0.4, 0.7, avg)
        eta, tau = eta + d_eta, tau + d_tau
        hp.eta.grad, hp.tau.grad = -g_eta, -g_tau
        opt.step()
        torch.testing.assert_close(hp.eta.detach(), eta, rtol=0, atol=1e-14)
        torch.testing.assert_close(hp.tau.detach(), tau, rtol=0, atol=1e-14)
        if k == 1:
            saved = (hp.eta.detach().clone(), hp.tau.detach().clone(), copy.deepcopy(opt.state_dict()))  # as a checkpoint writes it
    after = (hp.eta.detach().clone(), hp.tau.detach().clone())
    again = GaussianHyperPolicy(saved[0].clone(), saved[1].clone())
    opt2 = FisherNormalizedAscent(again.eta, again.tau, lr=0.4, trial_dims=1, average=0.7)
    opt2.load_state_dict(saved[2])
    again.eta.grad, again.tau.grad = -grads[2][0], -grads[2][1]
    opt2.step()
    assert torch.equal(again.eta.detach(), after[0]) and torch.equal(again.tau.detach(), after[1])
    # per trial: trial 1 alone takes the same three steps
    one = GaussianHyperPolicy(torch.zeros(4, dtype=D64), torch.ones(4, dtype=D64))
    batch = GaussianHyperPolicy(torch.zeros(3, 4, dtype=D64), torch.ones(3, 4, dtype=D64))
    o1 = FisherNormalizedAscent(one.eta, one.tau, lr=0.4, average=0.7)
    ob = FisherNormalizedAscent(batch.eta, batch.tau, lr=0.4, trial_dims=1, average=0.7)
    for g_eta, g_tau in grads:
        one.eta.grad, one.tau.grad = -g_eta[1], -g_tau[1]
        batch.eta.grad, batch.tau.grad = -g_eta, -g_tau
        o1.step()
        ob.step()
    torch.testing.assert_close(one.eta.detach(), batch.eta.detach()[1], rtol=0, atol=1e-15)
    torch.testing.assert_close(one.tau.detach(), batch.tau.detach()[1], rtol=0, atol=1e-15)
    for beta in (-0.5, 1.0):
        with pytest.raises(ValueError, match="average"):
            FisherNormalizedAscent(hp.eta, hp.tau, lr=0.4, trial_dims=1, average=beta)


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
