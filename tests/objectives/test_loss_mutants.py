"""Tests written for mutants of the PGPE loss module (objectives/pgpe.py) and the shared loss
helpers (objectives/_common.py) that survived the mutation run (docs/testing.md, "Mutation
testing"): the surrogate away from the point where it was estimated, the scaled path of weights
beyond exp(177) (float64) at trial dims (), (2,) and (2, 3), the fused path's value per trial
and its diagnostics, the records read (the newest iteration, the shapes, the dtypes, the error
messages) and the diagnostics' values and dtypes. The library's estimator functions are the
reference throughout. The mutants each test kills are named in its docstring (mutmut's names, in
pgpe_rl.objectives.<module>; ǁ written as .)."""

from __future__ import annotations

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
    iw_pgpe_ob_gradient,
    log_importance_weights,
    moving_average_baseline,
    natural_gradient_scale,
    pgpe_gradient,
    pgpe_optimal_baseline,
    pgpe_optimal_baseline_blockwise,
    pgpe_optimal_baseline_per_coordinate,
    truncate_log_weights,
)
from pgpe_rl.estimators.baselines import unscale
from pgpe_rl.objectives import GaussianReinforceLoss, PGPELoss
from pgpe_rl.objectives._common import newest_iteration, read_gaussian_records
from pgpe_rl.objectives.pgpe import EstimatorSurrogate

from ._gaussian_records import gaussian_policy, gaussian_records

# every case under both forms of the fused kernel (the whole-records and chunked passes in torch
# ops and compiled): the loss module's outputs come from whichever runs
pytestmark = pytest.mark.usefixtures("fused_backend")

D64 = torch.float64
BATCHES = [(), (2,), (2, 3)]
N, D = 7, 4  # n ≠ d, and neither is a trial dim: a wrong dim is a wrong shape or a wrong number
OVERFLOW = 0.25 * math.log(torch.finfo(D64).max)  # 177: above it the coefficients are scaled


def _hp(gen, batch, d=D, dyadic=False):
    """ρ = (η, τ); with ``dyadic`` η is a multiple of 1/8 (so that η + 1 − η is exactly 1)."""
    if dyadic:
        eta = torch.randint(-16, 16, (*batch, d), generator=gen).to(D64) / 8
    else:
        eta = torch.randn(*batch, d, generator=gen, dtype=D64)
    return GaussianHyperPolicy(eta, 0.5 + torch.rand(*batch, d, generator=gen, dtype=D64))


def _offsets(batch):
    """A different log-weight level per trial, all above the scaled path's threshold: 190, 200, …"""
    return 190.0 + 10.0 * torch.arange(math.prod(batch), dtype=D64).reshape(batch)


def _reuse(gen, hp, n=N, offset=None):
    """Records drawn from a ρ′ near ρ; with ``offset`` ([*B]) the recorded log q is lowered by
    the offset and up to 3 more, so that log w ≈ offset + 0…3 (weights e^190 and beyond)."""
    eta, tau = hp.eta.detach(), hp.tau.detach()
    batch, d = eta.shape[:-1], eta.shape[-1]
    eta_p = eta + 0.3 * tau * torch.randn(*batch, d, generator=gen, dtype=D64)
    tau_p = tau * (0.9 + 0.2 * torch.rand(*batch, d, generator=gen, dtype=D64))
    theta = eta_p.unsqueeze(-2) + tau_p.unsqueeze(-2) * torch.randn(*batch, n, d, generator=gen, dtype=D64)
    log_q = hyper_log_prob(theta, eta_p, tau_p)
    if offset is not None:
        log_q = log_q - offset.unsqueeze(-1) - 3.0 * torch.rand(*batch, n, generator=gen, dtype=D64)
    returns = -(theta - 0.5).square().sum(-1) + 0.1 * torch.randn(*batch, n, generator=gen, dtype=D64)
    return TensorDict({"theta": theta, "return": returns, "sample_log_prob": log_q}, batch_size=[*batch, n])


def _iw_ob_reference(td, eta, tau, truncation=None, natural=False):
    """IW-PGPE-OB from the estimator functions: (log w, truncated mask, b*, c_eta, c_tau, Ĝ)."""
    theta, r = td["theta"], td["return"]
    lw, mask = truncate_log_weights(log_importance_weights(theta, eta, tau, td["sample_log_prob"]), truncation)
    b = pgpe_optimal_baseline(theta, r, eta, tau, lw)
    c_eta, c_tau = advantage_coefficients(r, b, lw)
    g = pgpe_gradient(theta, r, eta, tau, b, lw)
    if natural:
        n_eta, n_tau = natural_gradient_scale(tau)
        c_eta, c_tau = c_eta * n_eta.unsqueeze(-2), c_tau * n_tau.unsqueeze(-2)
    return lw, mask, b, c_eta, c_tau, g


def _surrogate(theta, c_eta, c_tau, eta, tau, eta0, tau0):
    """S(ρ′) per trial with the coefficients frozen: 1/n Σₙ Σᵢ (c^η log p(θ|η′, τ₀) + c^τ log p(θ|η₀, τ′))."""
    lp_eta = hyper_log_prob_terms(theta, eta, tau0)
    lp_tau = hyper_log_prob_terms(theta, eta0, tau)
    return ((c_eta * lp_eta).sum(-1) + (c_tau * lp_tau).sum(-1)).mean(-1)


def _rel(x, ref):
    return ((x - ref).abs().max() / ref.abs().max()).item()


# -- the scaled path (weights beyond e^177): the loss, its gradient, its diagnostics ----------------


@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("truncation", [None, math.exp(191.5)])
def test_scaled_path_at_rho_is_the_estimator_and_its_diagnostics(gen, batch, truncation):
    """pgpe.EstimatorSurrogate.forward__mutmut_13, _17, _19, _22 (the loss at ρ′ = ρ not unscaled,
    its sign, its scale dropped, the trials' relative scale divided instead of multiplied) and
    pgpe.PGPELoss._composed__mutmut_107, _108, _110, _111, _114, _115, _116, _119, _121, _124,
    _126 (the per-trial scale and value over the wrong dims, the blocks' values subtracted or
    divided), _134 (the truncation mask dropped), _136, _145, _146 (the value's scale dropped or
    given as the ESS), _147, _148 (n_records from the wrong dim): with log-weights near 190 + 10·k
    (a different level per trial, truncated at c = e^191.5 or not) the coefficients are
    scaled; the loss is −Σ_trials S of the estimator functions' coefficients, −∇ρ loss is
    pgpe_gradient (and iw_pgpe_ob_gradient, composed), the estimate's value_log_scale is [*B] and
    exp(value_log_scale) · value is S per trial, and each diagnostic is the estimator's."""
    hp = _hp(gen, batch)
    td = _reuse(gen, hp, offset=_offsets(batch))
    loss = PGPELoss(hp, baseline="optimal", weighting="importance", truncation=truncation)
    out = loss(td)
    out["loss_pgpe"].backward()
    eta, tau = hp.eta.detach(), hp.tau.detach()
    lw, mask, b, c_eta, c_tau, g = _iw_ob_reference(td, eta, tau, truncation)
    assert lw.amax().item() > OVERFLOW
    s = _surrogate(td["theta"], c_eta, c_tau, eta, tau, eta, tau)
    assert torch.isfinite(s).all()
    torch.testing.assert_close(out["loss_pgpe"], -s.sum(), rtol=1e-10, atol=0)
    assert _rel(-hp.eta.grad, g.eta) < 1e-10 and _rel(-hp.tau.grad, g.tau) < 1e-10
    g_iw, b_iw = iw_pgpe_ob_gradient(td["theta"], td["return"], eta, tau, td["sample_log_prob"], truncation, method="composed")
    assert _rel(-hp.eta.grad, g_iw.eta) < 1e-10 and _rel(-hp.tau.grad, g_iw.tau) < 1e-10
    torch.testing.assert_close(out["baseline"], b, rtol=1e-12, atol=0)
    torch.testing.assert_close(out["baseline"], b_iw, rtol=1e-12, atol=0)
    torch.testing.assert_close(out["ess"], effective_sample_size(lw), rtol=1e-12, atol=0)
    torch.testing.assert_close(out["max_log_weight"], lw.amax(-1), rtol=1e-14, atol=0)
    torch.testing.assert_close(out["max_weight"], lw.amax(-1).exp(), rtol=1e-12, atol=0)
    torch.testing.assert_close(out["frac_truncated"], mask.to(D64).mean(-1), rtol=0, atol=0)
    if truncation is not None:
        assert 0 < mask.sum() < mask.numel()  # some truncated, some not
    torch.testing.assert_close(out["grad_norm"], g.norm(), rtol=1e-10, atol=0)
    assert out["n_records"].item() == N
    with torch.no_grad():
        est = loss.estimate(td["theta"], td["return"], td["sample_log_prob"], eta, tau)
    assert est.value_log_scale is not None and est.value_log_scale.shape == batch and est.value.shape == batch
    torch.testing.assert_close(unscale(est.value, est.value_log_scale), s, rtol=1e-10, atol=0)
    assert est.n_used == N


def test_a_trial_whose_weights_overflow_leaves_the_other_trials_estimate_exact(gen):
    """pgpe.PGPELoss._composed__mutmut_107, _110 (the value's scale the largest over all trials
    instead of one per trial: a trial 800 below the largest underflows to S = 0): with trial 0's
    log-weights near 190 and trial 1's near 1000 (S = +inf there, in float64), trial 0's S
    (exp(value_log_scale) · value) and gradient are the estimator functions' on its own records,
    trial 1's are ±inf without NaN, the loss −inf, and the diagnostics (log space) finite."""
    hp = _hp(gen, (2,))
    td = _reuse(gen, hp, offset=torch.tensor([190.0, 1000.0], dtype=D64))
    loss = PGPELoss(hp, baseline="optimal", weighting="importance")
    out = loss(td)
    out["loss_pgpe"].backward()
    eta, tau = hp.eta.detach(), hp.tau.detach()
    with torch.no_grad():
        est = loss.estimate(td["theta"], td["return"], td["sample_log_prob"], eta, tau)
    s = unscale(est.value, est.value_log_scale)
    own = td[0]
    lw0, _, b0, c_eta, c_tau, g0 = _iw_ob_reference(own, eta[0], tau[0])
    torch.testing.assert_close(s[0], _surrogate(own["theta"], c_eta, c_tau, eta[0], tau[0], eta[0], tau[0]), rtol=1e-10, atol=0)
    assert s[1].item() == math.inf and out["loss_pgpe"].item() == -math.inf
    assert _rel(-hp.eta.grad[0], g0.eta) < 1e-10 and _rel(-hp.tau.grad[0], g0.tau) < 1e-10
    assert torch.isinf(hp.eta.grad[1]).all() and torch.isinf(hp.tau.grad[1]).all()
    lw = log_importance_weights(td["theta"], eta, tau, td["sample_log_prob"])
    assert lw[1].amax().item() > 1000.0
    torch.testing.assert_close(out["baseline"], pgpe_optimal_baseline(td["theta"], td["return"], eta, tau, lw), rtol=1e-12, atol=0)
    torch.testing.assert_close(out["ess"], effective_sample_size(lw), rtol=1e-12, atol=0)
    torch.testing.assert_close(out["max_log_weight"], lw.amax(-1), rtol=1e-14, atol=0)
    assert out["max_weight"][1].item() == math.inf


def _assert_frozen_surrogate(est, td, c_eta, c_tau, eta, tau, eta0, tau0, rtol):
    """EstimatorSurrogate at ρ′ = (eta, tau) has the value and gradient of the surrogate with the
    coefficients frozen at ρ₀ = (eta0, tau0), computed by autograd through :func:`_surrogate`."""
    value = EstimatorSurrogate.apply(eta, tau, eta0, tau0, est)
    d_eta, d_tau = torch.autograd.grad(value, (eta, tau))
    ref_eta, ref_tau = eta.detach().clone().requires_grad_(), tau.detach().clone().requires_grad_()
    ref = -_surrogate(td["theta"], c_eta, c_tau, ref_eta, ref_tau, eta0, tau0).sum()
    r_eta, r_tau = torch.autograd.grad(ref, (ref_eta, ref_tau))
    torch.testing.assert_close(value, ref, rtol=rtol, atol=0)
    assert _rel(d_eta, r_eta) < rtol and _rel(d_tau, r_tau) < rtol


@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("scaled", [False, True])
def test_the_surrogate_away_from_rho_is_the_frozen_surrogate(gen, batch, scaled):
    """pgpe.EstimatorSurrogate.forward__mutmut_24–_29 (S(ρ) not unscaled, or None, at ρ′ ≠ ρ),
    .backward__mutmut_18 (the ρ′ = ρ shortcut taken where δ = η′ − η₀ is exactly 1), and
    pgpe.PGPELoss._composed__mutmut_95, _99, _129, _130 (the mean coefficients c̄ left scaled or
    None): at ρ′ ≠ ρ (δ = 1 exactly in some coordinates, τ′ = τ₀ exactly in some) the Function's
    value is −Σ_trials S(ρ′) with the coefficients of the estimator functions frozen at ρ₀, and
    its gradient is autograd's through that S; with weights near e^190… (scaled) and without."""
    hp = _hp(gen, batch, dyadic=True)
    td = _reuse(gen, hp, offset=_offsets(batch) if scaled else None)
    loss = PGPELoss(hp, baseline="optimal", weighting="importance")
    eta0, tau0 = hp.eta.detach(), hp.tau.detach()
    with torch.no_grad():
        est = loss.estimate(td["theta"], td["return"], td["sample_log_prob"], eta0, tau0)
    assert (est.value_log_scale is not None) == scaled
    _, _, _, c_eta, c_tau, _ = _iw_ob_reference(td, eta0, tau0)
    coord = torch.arange(D) % 2 == 0
    delta = torch.where(coord, 1.0, 0.1 * torch.randn(*batch, D, generator=gen, dtype=D64))
    eta = (eta0 + delta).requires_grad_()
    assert bool((eta.detach() - eta0)[..., coord].eq(1.0).all())
    tau = torch.where(coord, tau0, tau0 * (0.8 + 0.4 * torch.rand(*batch, D, generator=gen, dtype=D64))).requires_grad_()
    _assert_frozen_surrogate(est, td, c_eta, c_tau, eta, tau, eta0, tau0, rtol=1e-10)


@pytest.mark.parametrize("moved", ["eta", "tau"])
def test_one_block_at_rho_and_the_other_moved_takes_the_formulas(gen, moved):
    """pgpe.EstimatorSurrogate.forward__mutmut_3 (``or`` for ``and`` in ρ′ = ρ: the shortcut
    taken where only one of η′, τ′ is the point of the estimate): with η′ the very tensor η₀ and
    τ′ ≠ τ₀ (and the other way round) the value and gradient are the frozen surrogate's at ρ′."""
    batch = (2,)
    hp = _hp(gen, batch)
    td = _reuse(gen, hp)
    loss = PGPELoss(hp, baseline="optimal", weighting="importance")
    eta = hp.eta.detach().clone().requires_grad_()
    tau = hp.tau.detach().clone().requires_grad_()
    eta0, tau0 = eta.detach(), tau.detach()  # the same memory: ρ′ = ρ for that block
    with torch.no_grad():
        est = loss.estimate(td["theta"], td["return"], td["sample_log_prob"], eta0, tau0)
    _, _, _, c_eta, c_tau, _ = _iw_ob_reference(td, eta0, tau0)
    if moved == "eta":
        eta_in, tau_in = (eta0 + 0.2).requires_grad_(), tau
    else:
        eta_in, tau_in = eta, (tau0 * 1.3).requires_grad_()
    _assert_frozen_surrogate(est, td, c_eta, c_tau, eta_in, tau_in, eta0, tau0, rtol=1e-12)


# -- the fused path (n·d ≥ 4096) ---------------------------------------------------------------------


@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("natural", [False, True])
def test_fused_estimate_value_per_trial_and_its_ess(gen, batch, natural):
    """pgpe.PGPELoss._from_fused__mutmut_27, _30, _31 (the natural gradient's value summed over
    all or the wrong dims: one total or a [d]/[*B₀, d] tensor instead of one per trial) and
    _66, _75 (the fused pass's ESS dropped and recomputed), and _common.SampleReuseLoss.
    _output__mutmut_36, _39 (no truncation mask: frac_truncated in float32): above the threshold (n·d = 4096) the
    estimate's value is S per trial [*B] of the estimator functions' coefficients (natural-scaled
    where asked), the loss −Σ S, −∇ρ loss pgpe_gradient (natural-scaled), and the ESS reported is
    the fused pass's own, bit for bit (no second pass over the weights), none truncated (float64)."""
    from pgpe_rl.estimators._fused import fused_iw_pgpe_ob

    d, n = 16, 256
    hp = _hp(gen, batch, d=d)
    td = _reuse(gen, hp, n=n)
    loss = PGPELoss(hp, baseline="optimal", weighting="importance", natural=natural)
    eta, tau = hp.eta.detach(), hp.tau.detach()
    theta, r, log_q = td["theta"], td["return"], td["sample_log_prob"]
    with torch.no_grad():
        est = loss.estimate(theta, r, log_q, eta, tau)
    lw, _, b, c_eta, c_tau, g = _iw_ob_reference(td, eta, tau, natural=natural)
    s = _surrogate(theta, c_eta, c_tau, eta, tau, eta, tau)
    assert est.value_log_scale is None and est.value.shape == batch
    torch.testing.assert_close(est.value, s, rtol=1e-11, atol=0)
    out = loss(td)
    out["loss_pgpe"].backward()
    torch.testing.assert_close(out["loss_pgpe"], -s.sum(), rtol=1e-11, atol=0)
    n_eta, n_tau = natural_gradient_scale(tau) if natural else (1.0, 1.0)
    assert _rel(-hp.eta.grad, n_eta * g.eta) < 1e-11 and _rel(-hp.tau.grad, n_tau * g.tau) < 1e-11
    fused = fused_iw_pgpe_ob(theta, r, eta, tau, log_q, None, details=True)
    assert torch.equal(out["ess"], fused.ess)
    assert fused.truncated is None  # no mask without truncation: none truncated, in the parameters' dtype
    assert out["frac_truncated"].dtype == D64 and torch.equal(out["frac_truncated"], torch.zeros(batch, dtype=D64))
    torch.testing.assert_close(out["ess"], effective_sample_size(lw), rtol=1e-12, atol=0)


def test_the_fused_path_starts_at_exactly_4096_records_times_dims(gen, fused_calls):
    """pgpe.PGPELoss._fused_applies__mutmut_20 (n·d > 4096 instead of ≥): the class docstring's
    rule, n·d ≥ 4096 per trial: 256 × 16 takes the fused kernel, 315 × 13 = 4095 does not."""
    hp = _hp(gen, (2,), d=16)
    PGPELoss(hp, baseline="optimal", weighting="importance")(_reuse(gen, hp, n=256))
    assert len(fused_calls) == 1
    hp = _hp(gen, (2,), d=13)
    PGPELoss(hp, baseline="optimal", weighting="importance")(_reuse(gen, hp, n=315))
    assert len(fused_calls) == 1


def test_a_nan_return_on_the_fused_path_is_named(gen):
    """pgpe.PGPELoss.estimate__mutmut_34, _35 (``or`` / ``is None`` in the fused result's check:
    ``None.finite`` read where the fused kernel refuses its inputs): a NaN return at fused size
    falls back to the composition, which names the record, before any gradient is written."""
    hp = _hp(gen, (3,), d=16)
    td = _reuse(gen, hp, n=256)
    td["return"][1, 5] = float("nan")
    with pytest.raises(ValueError, match=r"returns contains a non-finite value nan at index \(1, 5\)"):
        PGPELoss(hp, baseline="optimal", weighting="importance")(td)
    assert hp.eta.grad is None and hp.tau.grad is None


# -- the records read ----------------------------------------------------------------------------


@pytest.mark.parametrize("weighting", ["none", "naive", "importance"])
def test_in_keys_are_the_records_read_and_serve_as_keywords(gen, weighting):
    """pgpe.PGPELoss._record_keys__mutmut_3, _4, _5 (sample_log_prob not read for importance
    weighting, or None read instead): in_keys are θ and the return, and the sampling log-density
    exactly for weighting="importance"; calling the loss with them as keywords is the
    TensorDict call."""
    hp = _hp(gen, (2,))
    td = _reuse(gen, hp)
    loss = PGPELoss(hp, baseline="optimal", weighting=weighting)
    want = ["theta", "return"] + (["sample_log_prob"] if weighting == "importance" else [])
    # weighting="none" reads the iteration too, to keep the newest one's records (session 41)
    assert loss.in_keys == want + (["iteration"] if weighting == "none" else [])
    by_td = loss(td.select(*loss.in_keys, strict=False))  # these records hold no iteration
    assert by_td["n_records"] == loss(td)["n_records"]
    by_keywords = dict(zip(loss.out_keys, loss(**{key: td[key] for key in want})))
    for key in ("loss_pgpe", "baseline", "ess", "grad_norm"):
        assert torch.equal(by_keywords[key], by_td[key])


def _iterations(gen, hp, counts, trailing=False):
    """Records of several iterations (``counts`` records each, iteration 0, 1, …), the
    iteration entry [*B, n] (or [*B, n, 1] with ``trailing``)."""
    parts = []
    for it, n in enumerate(counts):
        part = _reuse(gen, hp, n=n)
        shape = (*part.batch_size, 1) if trailing else tuple(part.batch_size)
        part["iteration"] = torch.full(shape, it)
        parts.append(part)
    return torch.cat(parts, -1)


@pytest.mark.parametrize("batch", BATCHES)
@pytest.mark.parametrize("trailing", [False, True])
def test_on_policy_loss_uses_the_newest_iteration_only(gen, batch, trailing):
    """_common.newest_iteration__mutmut_14 (the [*B, n, 1] iteration entry replaced by None) and
    _31, _33 (the second trial's row read: an IndexError with one trial): with three iterations of
    5, 4, 6 records, the on-policy loss's −∇ρ is pgpe_gradient (optimal baseline) of the newest
    iteration's 6 records, at trial dims () too, with the iteration entry [*B, n] or [*B, n, 1]."""
    hp = _hp(gen, batch)
    td = _iterations(gen, hp, (5, 4, 6), trailing)
    out = PGPELoss(hp, baseline="optimal")(td)
    out["loss_pgpe"].backward()
    newest = td[..., -6:]
    eta, tau = hp.eta.detach(), hp.tau.detach()
    theta, r = newest["theta"], newest["return"]
    g = pgpe_gradient(theta, r, eta, tau, pgpe_optimal_baseline(theta, r, eta, tau))
    torch.testing.assert_close(-hp.eta.grad, g.eta, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(-hp.tau.grad, g.tau, rtol=1e-12, atol=1e-12)
    assert out["n_records"].item() == 6


def test_newest_iteration_returns_the_records_themselves_when_nothing_is_dropped(gen):
    """_common.newest_iteration__mutmut_4 (the entry read without a default: records without an
    iteration entry refused) and _34 (the records always indexed: a copy of the whole store where
    every record is of the newest iteration): without an iteration entry, or with one iteration
    only, the records are returned as they are (the same object, no copy), and the on-policy
    loss reads records without an iteration entry."""
    hp = _hp(gen, (2,))
    td = _reuse(gen, hp)
    assert newest_iteration(td, "iteration", torch.Size([2])) is td
    out = PGPELoss(hp, baseline="optimal")(td)
    assert out["n_records"].item() == N
    one = _iterations(gen, hp, (5,))
    assert newest_iteration(one, "iteration", torch.Size([2])) is one


def test_trials_with_different_iterations_are_refused_by_name(gen):
    hp = _hp(gen, (2,))
    td = _iterations(gen, hp, (3, 3))
    td["iteration"][1, 0] = 1
    msg = "records entry 'iteration' differs across trials; every trial must hold the same iterations"
    with pytest.raises(ValueError) as err:
        newest_iteration(td, "iteration", torch.Size([2]))
    assert str(err.value) == msg


# -- the diagnostics: baseline summaries and dtypes --------------------------------------------------


def _symmetric_reuse(gen, hp, p=4):
    """Two iterations of mirrored records [θ⁺₁ … θ⁺_P, θ⁻₁ … θ⁻_P], from ρ′ near ρ."""
    eta, tau = hp.eta.detach(), hp.tau.detach()
    batch = eta.shape[:-1]
    parts = []
    for _ in range(2):
        e = eta + 0.2 * torch.randn(eta.shape, generator=gen, dtype=D64)
        t = tau * (0.9 + 0.2 * torch.rand(tau.shape, generator=gen, dtype=D64))
        eps = t.unsqueeze(-2) * torch.randn(*batch, p, eta.shape[-1], generator=gen, dtype=D64)
        theta = torch.cat([e.unsqueeze(-2) + eps, e.unsqueeze(-2) - eps], -2)
        r = -(theta - 0.5).square().sum(-1)
        parts.append(TensorDict({"theta": theta, "return": r, "sample_log_prob": hyper_log_prob(theta, e, t)}, batch_size=[*batch, 2 * p]))
    return torch.cat(parts, -1)


@pytest.mark.parametrize("batch", BATCHES)
def test_baseline_diagnostic_is_the_estimators_baseline_summarised(gen, batch):
    """_common.summarize_baseline__mutmut_1, _2, _3, _10 (the two blocks' baselines combined other
    than by their mean), _20, _23 (a constant baseline in the default float32), _37 (the mean over
    the wrong dim: an error at trial dims (), a [2, k] tensor at (2, 3)): the ``baseline``
    diagnostic, [*B] in the parameters' dtype, is 0 for none, the mean over the records of the
    moving average's per-record baselines, the mean over coordinates and both blocks of the
    per-coordinate optimal baselines, and the mean of the two blocks' optimal baselines of
    symmetric records with reuse."""
    hp = _hp(gen, batch)
    eta, tau = hp.eta.detach(), hp.tau.detach()
    td = _reuse(gen, hp)
    theta, r, log_q = td["theta"], td["return"], td["sample_log_prob"]

    def check(out, want):
        assert out["baseline"].dtype == D64 and out["baseline"].shape == batch
        torch.testing.assert_close(out["baseline"], want, rtol=1e-13, atol=1e-13)

    check(PGPELoss(hp, baseline="none")(td), torch.zeros(batch, dtype=D64))
    b_moving, _ = moving_average_baseline(r, None, 0.1)
    assert b_moving.shape == (*batch, N)
    check(PGPELoss(hp, baseline="moving")(td), b_moving.mean(-1))
    lw = log_importance_weights(theta, eta, tau, log_q)
    b_eta, b_tau = pgpe_optimal_baseline_per_coordinate(theta, r, eta, tau, lw)
    assert b_eta.shape == (*batch, 1, D) and not torch.allclose(b_eta, b_tau)
    check(PGPELoss(hp, baseline="optimal_per_coordinate", weighting="importance")(td), torch.cat((b_eta, b_tau), -1).mean((-1, -2)))
    sym = _symmetric_reuse(gen, hp)
    ts, rs = sym["theta"], sym["return"]
    b_eta, b_tau = pgpe_optimal_baseline_blockwise(ts, rs, eta, tau, log_importance_weights(ts, eta, tau, sym["sample_log_prob"]))
    assert b_eta.shape == batch and not torch.allclose(b_eta, b_tau)
    check(PGPELoss(hp, baseline="optimal", symmetric=True, weighting="importance")(sym), torch.stack((b_eta, b_tau)).mean(0))


@pytest.mark.parametrize("batch", BATCHES)
def test_weight_diagnostics_without_weights_or_truncation(gen, batch):
    """_common.SampleReuseLoss._output__mutmut_2, _5, _9 (the ESS without weights None or in
    float32), _14, _17 (max log-weight in float32), _19, _21, _24 (frac_truncated None or in
    float32 without weights), _36, _39 (in float32 with weights but no truncation): without
    weights the ESS is n, the largest log-weight 0 and weight 1, none truncated; with importance
    weights but no truncation none truncated; each [*B] in the parameters' dtype (float64)."""
    hp = _hp(gen, batch)
    td = _reuse(gen, hp)
    out = PGPELoss(hp, baseline="optimal", weighting="naive")(td)
    for key, want in (("ess", float(N)), ("max_log_weight", 0.0), ("max_weight", 1.0), ("frac_truncated", 0.0)):
        assert out[key].dtype == D64 and torch.equal(out[key], torch.full(batch, want, dtype=D64)), key  # equal ignores dtype
    out = PGPELoss(hp, baseline="optimal", weighting="importance")(td)
    assert out["frac_truncated"].dtype == D64 and torch.equal(out["frac_truncated"], torch.zeros(batch, dtype=D64))
    lw = log_importance_weights(td["theta"], hp.eta.detach(), hp.tau.detach(), td["sample_log_prob"])
    assert out["max_log_weight"].dtype == D64 and out["ess"].dtype == D64
    torch.testing.assert_close(out["ess"], effective_sample_size(lw), rtol=1e-12, atol=0)


# -- read_gaussian_records (the REINFORCE family's records) ----------------------------------------


def _gaussian(gen, batch=(2,), t=5, ell=3, k=2):
    pol = gaussian_policy(gen, batch=batch, ell=ell, k=k)
    td = gaussian_records(gen, pol, n=6, t=t, iters=1)
    return pol, td, GaussianReinforceLoss(pol).tensor_keys


def test_read_gaussian_records_casts_to_the_dtype_asked(gen):
    """_common.read_gaussian_records__mutmut_25, _30, _31, _40, _46, _55, _60, _61 (the features',
    actions' or returns' dtype not passed on: float32 records left float32): float32 records are
    read as float64 when float64 is asked, unchanged in value."""
    _, td, keys = _gaussian(gen)
    td32 = td.apply(lambda x: x.float() if x.is_floating_point() else x)
    features, action, returns = read_gaussian_records(td32, keys, torch.Size([2]), 3, 2, D64)
    for x, key in ((features, "features"), (action, "action"), (returns, "return")):
        assert x.dtype == D64 and torch.equal(x, td32[key].to(D64)), key


def test_read_gaussian_records_at_trial_dims_none_with_t_not_ell(gen):
    """_common.read_gaussian_records__mutmut_17 (T read from dim 2 instead of −2: ℓ at trial dims
    ()): records [n, T, ℓ] with T = 5 ≠ ℓ = 3 are read as they are."""
    _, td, keys = _gaussian(gen, batch=())
    features, action, returns = read_gaussian_records(td, keys, torch.Size([]), 3, 2, D64)
    assert features.shape == (6, 5, 3) and action.shape == (6, 5, 2) and returns.shape == (6,)
    assert torch.equal(features, td["features"]) and torch.equal(returns, td["return"])


def test_read_gaussian_records_errors_name_the_key_and_the_shapes(gen):
    """_common.read_gaussian_records__mutmut_8, _10 (a missing features entry: tensordict's own
    KeyError, or one without a message), _14, _15 (features of the wrong rank: no message, or a
    TypeError), _24, _30, _32, _33 (the features' name in the shape error wrong), _54, _60, _62,
    _63 (the returns' name wrong): each error's whole message names the key, what it is, and the
    shape expected and got."""
    _, td, keys = _gaussian(gen)
    batch = torch.Size([2])

    def message(exc_type, records):
        with pytest.raises(exc_type) as err:
            read_gaussian_records(records, keys, batch, 3, 2, D64)
        return err.value.args[0]

    present = sorted(map(str, td.exclude("features").keys(True, True)))
    assert message(KeyError, td.exclude("features")) == (
        f"records have no entry 'features' (features); present: {present} (records of episodes that end early "
        "hold their length and the trajectory statistics instead)")
    flat = td.clone()
    flat["features"] = torch.zeros(2, 6, 15, dtype=D64)
    assert message(ValueError, flat) == "records entry 'features' must have shape [*B, n, T, ℓ]; got [2, 6, 15]"
    wide = td.clone()
    wide["features"] = torch.zeros(2, 6, 5, 4, dtype=D64)
    assert message(ValueError, wide) == "records entry 'features' (features) must have shape [2, 6, 5, 3]; got [2, 6, 5, 4]"
    bad_action = td.clone()
    bad_action["action"] = torch.zeros(2, 6, 5, 3, dtype=D64)
    assert message(ValueError, bad_action) == "records entry 'action' (action) must have shape [2, 6, 5, 2]; got [2, 6, 5, 3]"
    bad_return = td.clone()
    bad_return["return"] = torch.zeros(2, 6, 2, dtype=D64)
    assert message(ValueError, bad_return) == "records entry 'return' (return) must have shape [2, 6]; got [2, 6, 2]"


# -- reading the records: batch, missing entries, trailing singletons, dtypes -----------------------


def test_record_batch_errors_name_the_batch_expected_and_got(gen):
    """_common.check_record_batch__mutmut_2 (``and`` for ``or``: a batch of the right rank but the
    wrong trial sizes, or of the right trial sizes but the wrong rank, let through) and _15–_17 (the
    empty records' message): each is refused with the whole message."""
    hp = _hp(gen, (2,))
    td = _reuse(gen, hp)
    loss = PGPELoss(hp, baseline="optimal", weighting="naive")
    wrong_trials = _reuse(gen, _hp(gen, (3,)))
    wrong_rank = torch.stack([td, td], 1)  # [2, 2, 7]
    for records, got in ((wrong_trials, "[3, 7]"), (wrong_rank, "[2, 2, 7]")):
        with pytest.raises(ValueError) as err:
            loss(records)
        assert str(err.value) == f"records must have batch size [*B, n] with *B = [2] (the trial dims of the parameters); got {got}"
    with pytest.raises(ValueError) as err:
        loss(td[..., :0])
    assert str(err.value) == "no records (n = 0)"
    assert hp.eta.grad is None


def test_a_missing_entry_is_named_with_the_leaves_present(gen):
    """_common.read_per_record__mutmut_9 (tensordict's own KeyError) and _17–_22 (the entries
    listed without the nested leaves, or with the nested TensorDict itself): the KeyError's
    message names the key, what it is, and every leaf present, nested ones as tuples."""
    hp = _hp(gen, (2,))
    td = _reuse(gen, hp).exclude("sample_log_prob")
    td["extra", "a"] = torch.zeros(2, N)
    with pytest.raises(KeyError) as err:
        PGPELoss(hp, baseline="optimal", weighting="importance")(td)
    assert err.value.args == ("records have no entry 'sample_log_prob' (sample_log_prob); present: [\"('extra', 'a')\", 'return', 'theta']",)


@pytest.mark.parametrize("batch", [(), (1,), (2,)])
def test_per_record_scalars_with_a_trailing_singleton_are_read(gen, batch):
    """_common.read_per_record__mutmut_25, _28, _29 (the trailing singleton of a per-record scalar
    not removed, or None), _30, _31, _32 (removed from the wrong dim: every size-1 dim, dim 1, or
    dim −2): returns and log-densities [*B, n, 1], as TorchRL writes rewards, give the loss and
    gradient of the same records [*B, n] bit for bit, at trial dims (), (1,) and (2,)."""
    hp = _hp(gen, batch)
    td = _reuse(gen, hp)
    col = td.clone()
    col["return"] = td["return"].unsqueeze(-1)
    col["sample_log_prob"] = td["sample_log_prob"].unsqueeze(-1)
    loss = PGPELoss(hp, baseline="optimal", weighting="importance")
    want = loss(td)
    want["loss_pgpe"].backward()
    g_eta, g_tau = hp.eta.grad.clone(), hp.tau.grad.clone()
    hp.zero_grad()
    got = loss(col)
    got["loss_pgpe"].backward()
    assert torch.equal(got["loss_pgpe"], want["loss_pgpe"]) and torch.equal(got["ess"], want["ess"])
    assert torch.equal(hp.eta.grad, g_eta) and torch.equal(hp.tau.grad, g_tau)


def test_a_trailing_singleton_is_taken_only_on_per_record_scalars(gen):
    """_common.read_entry with ``scalar`` ignored, and read_per_record passing ``scalar=True`` for
    every event shape: θ [*B, n, d, 1] (PGPELoss) and actions [*B, n, T, k, 1]
    (read_gaussian_records) are shape errors naming the entry, not squeezed into the records."""
    hp = _hp(gen, (2,))
    td = _reuse(gen, hp)
    col = td.clone()
    col["theta"] = td["theta"].unsqueeze(-1)
    with pytest.raises(ValueError, match=rf"'theta' \(theta\) must have shape \[2, {N}, {D}\]; got \[2, {N}, {D}, 1\]"):
        PGPELoss(hp, baseline="optimal", weighting="importance")(col)
    _, gtd, keys = _gaussian(gen)
    bad = gtd.clone()
    bad["action"] = gtd["action"].unsqueeze(-1)
    with pytest.raises(ValueError, match=r"'action' \(action\) must have shape \[2, 6, 5, 2\]; got \[2, 6, 5, 2, 1\]"):
        read_gaussian_records(bad, keys, torch.Size([2]), 3, 2, D64)


def test_float32_records_are_read_in_the_parameters_dtype(gen):
    """_common.read_per_record__mutmut_39, _41 (floating records never cast, or cast to None):
    float32 records with float64 parameters give the loss and gradient of those records cast to
    float64, bit for bit."""
    hp = _hp(gen, (2,))
    td32 = _reuse(gen, hp).apply(lambda x: x.float())
    td64 = td32.apply(lambda x: x.to(D64))
    loss = PGPELoss(hp, baseline="optimal", weighting="importance")
    want = loss(td64)
    want["loss_pgpe"].backward()
    g_eta = hp.eta.grad.clone()
    hp.zero_grad()
    got = loss(td32)
    got["loss_pgpe"].backward()
    assert got["loss_pgpe"].dtype == D64 and torch.equal(got["loss_pgpe"], want["loss_pgpe"])
    assert torch.equal(hp.eta.grad, g_eta)


# -- the options ------------------------------------------------------------------------------------


def test_option_errors_give_the_whole_message(gen):
    """_common.SampleReuseLoss.__init____mutmut_4 (the baselines listed with a wrong separator),
    _21 (the moving baseline's message), _32 (xi ≤ 2 accepted): each message whole."""
    hp = _hp(gen, (2,))
    cases = (
        (dict(baseline="mean"), "baseline must be one of 'none', 'moving', 'optimal', 'optimal_per_coordinate'; got 'mean'"),
        (
            dict(baseline="moving", weighting="naive"),
            "baseline='moving' is the on-policy moving average of §3.3.1 (weighting='none'); with weighting='naive' use baseline='optimal'",
        ),
        (dict(baseline="moving", xi=1.5), "xi must be in (0, 1]; got 1.5"),
    )
    for kwargs, msg in cases:
        with pytest.raises(ValueError) as err:
            PGPELoss(hp, **kwargs)
        assert str(err.value) == msg


def test_xi_one_is_accepted_and_used(gen):
    """_common.SampleReuseLoss.__init____mutmut_31 (xi < 1 required instead of ≤ 1): ξ = 1 (the
    moving average is the last iteration's mean) is accepted, and the baseline of two calls is
    moving_average_baseline's with ξ = 1, chained."""
    hp = _hp(gen, (2,))
    loss = PGPELoss(hp, baseline="moving", xi=1.0)
    state = None
    for _ in range(2):
        td = _reuse(gen, hp)
        b, state = moving_average_baseline(td["return"], state, 1.0)
        torch.testing.assert_close(loss(td)["baseline"], b.mean(-1), rtol=1e-14, atol=0)


def test_a_truncation_below_one_is_accepted_and_used(gen):
    """_common.check_reuse_options__mutmut_19 (truncation > 1 required instead of > 0): c = 0.5 is
    accepted, and the weights are min{w, 0.5} (truncate_log_weights): the fraction truncated and
    −∇ρ loss are IW-PGPE-OB's with that cap."""
    hp = _hp(gen, (2,))
    td = _reuse(gen, hp)
    out = PGPELoss(hp, baseline="optimal", weighting="importance", truncation=0.5)(td)
    out["loss_pgpe"].backward()
    eta, tau = hp.eta.detach(), hp.tau.detach()
    lw, mask, _, _, _, g = _iw_ob_reference(td, eta, tau, 0.5)
    assert 0 < mask.sum() < mask.numel()
    torch.testing.assert_close(out["frac_truncated"], mask.to(D64).mean(-1), rtol=0, atol=0)
    torch.testing.assert_close(-hp.eta.grad, g.eta, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(-hp.tau.grad, g.tau, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("weighting", ["none", "importance"])
def test_integer_returns_are_read_as_the_parameters_dtype(weighting):
    """read_per_record cast only floating entries: int64 returns reached the estimators, whose
    baseline was then cast to int64 (b* = −7.63 became −7 and the loss 11.09 instead of 25.65,
    silently), or torch failed inside the loss ('mean(): could not infer output dtype')."""
    g = torch.Generator().manual_seed(3)
    theta = torch.randn(2, 8, 3, generator=g, dtype=torch.float64)
    returns = torch.randint(-20, 5, (2, 8), generator=g)
    eta, tau = torch.zeros(2, 3, dtype=torch.float64), torch.ones(2, 3, dtype=torch.float64)
    log_q = hyper_log_prob(theta, eta + 0.2, tau)
    out = {}
    for r in (returns, returns.to(torch.float64)):
        hp = GaussianHyperPolicy(eta.clone(), tau.clone())
        loss = PGPELoss(hp, baseline="optimal", weighting=weighting)
        td = TensorDict({"theta": theta, "return": r, "sample_log_prob": log_q}, batch_size=[2, 8])
        o = loss(td)
        o["loss_pgpe"].backward()
        out[r.dtype] = (o["loss_pgpe"].detach(), o["baseline"], hp.eta.grad.clone())
    for a, b in zip(out[torch.int64], out[torch.float64]):
        assert torch.equal(a, b)


def test_read_per_record_casts_numbers_only_and_nothing_without_a_dtype():
    """_common.x_read_per_record__mutmut_38, _39: a bool entry is not cast to the parameters' dtype
    (since session 41 it is refused, naming the entry: no loss reads a bool as a number), and
    without a dtype the entry is returned as it is (the same tensor)."""
    from pgpe_rl.objectives._common import read_per_record

    flags = torch.tensor([True, False, True])
    td = TensorDict({"flag": flags, "return": torch.tensor([1, 2, 3])}, batch_size=[3])
    with pytest.raises(ValueError, match=r"records entry 'flag' \(flag\) must hold real numbers; got torch.bool"):
        read_per_record(td, "flag", torch.Size([]), (), "flag", torch.float64)
    assert read_per_record(td, "flag", torch.Size([]), (), "flag", None) is flags
    same = read_per_record(td, "return", torch.Size([]), (), "return", None)
    assert same is td.get("return") and same.dtype == torch.int64
    assert read_per_record(td, "return", torch.Size([]), (), "return", torch.float64).dtype == torch.float64
