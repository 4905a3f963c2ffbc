"""Tests written against surviving mutants of the fused IW-PGPE-OB kernel (pgpe_rl/estimators/_fused.py):
the single-trial and multi-level-batch paths, the robust (dominant record) path with its details,
the overflow flag, the tiling of short rows with several trials, one record, inputs near the
floating-point range, and fused_applicable's rules. The reference is always the composition of
log_importance_weights, truncate_log_weights, pgpe_optimal_baseline, advantage_coefficients,
pgpe_gradient and effective_sample_size (or, where the composition itself loses accuracy to a
dominant record, the 60-digit evaluation of test_fused.py)."""

from __future__ import annotations

import math

import pytest
import torch

from pgpe_rl.estimators import (
    advantage_coefficients,
    effective_sample_size,
    hyper_log_prob,
    hyper_score,
    iw_pgpe_ob_gradient,
    log_importance_weights,
    pgpe_gradient,
    pgpe_optimal_baseline,
    truncate_log_weights,
)
from pgpe_rl.estimators._fused import fused_applicable, fused_iw_pgpe_ob
from tests.estimators.test_fused import _decimal_reference, _reuse

# every case under both forms of the one pass over chunked records (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("fused_backend")

D64 = torch.float64


def _composed(theta, returns, eta, tau, log_q, truncation=None):
    """Everything a fused result holds, from the composition."""
    lw, mask = truncate_log_weights(log_importance_weights(theta, eta, tau, log_q), truncation)
    b = pgpe_optimal_baseline(theta, returns, eta, tau, lw)
    g = pgpe_gradient(theta, returns, eta, tau, b, lw)
    c, _ = advantage_coefficients(returns, b, lw)
    return dict(lw=lw, mask=mask, b=b, g_eta=g.eta, g_tau=g.tau, mean_coef=c[..., 0].mean(-1), ess=effective_sample_size(lw))


def _largest_baseline_weight(theta, eta, tau, lw):
    """max over records of b*'s weights wₙ² ‖fₙ‖² / Σ wₘ² ‖fₘ‖² (Thm 4.2)."""
    f_eta, f_tau = hyper_score(theta, eta, tau)
    sq = f_eta.square().sum(-1) + f_tau.square().sum(-1)
    return torch.softmax(2.0 * lw + sq.log(), -1).amax(-1)


def _close(x, ref, rtol):
    assert x.shape == ref.shape and x.dtype == ref.dtype, (x.shape, ref.shape, x.dtype, ref.dtype)
    scale = ref.abs().amax().clamp_min(1e-300).item()
    torch.testing.assert_close(x, ref, rtol=rtol, atol=rtol * scale)


def _check_details(out, ref, truncation, details, rtol):
    """A FusedResult against the composition, every field."""
    assert out is not None
    assert out.finite is True
    _close(out.grad_eta, ref["g_eta"], rtol)
    _close(out.grad_tau, ref["g_tau"], rtol)
    _close(out.baseline, ref["b"], rtol)
    _close(out.log_weights, ref["lw"], 1e-12)
    if not details:
        assert out.truncated is None and out.mean_coef is None and out.ess is None
        return
    if truncation is None:
        assert out.truncated is None
    else:
        assert out.truncated.dtype == torch.bool and torch.equal(out.truncated, ref["mask"])
    _close(out.mean_coef, ref["mean_coef"], rtol)
    _close(out.ess, ref["ess"], 1e-10)


# (extra log-weight of record 5, truncation): the one-pass path, with a truncation mask; a record
# holding most of b*'s mass (the robust path), with it truncated (c = e⁵⁰) but still dominant;
# log-weights beyond ¼ of float64's exp range (the robust path for its size: log w + max log w
# would overflow).
CASES = [(0.0, None), (0.0, 2.0), (60.0, None), (60.0, math.exp(50.0)), (400.0, None)]


@pytest.mark.parametrize("extra,truncation", CASES)
@pytest.mark.parametrize("batch,chunk", [((), None), ((), 150), ((1,), None), ((2, 3), None), ((2, 3), 500)])
@pytest.mark.parametrize("details", [True, False])
def test_every_field_on_every_path_is_the_composition(gen, extra, truncation, batch, chunk, details):
    """One trial (*B = ()) takes the 1-D path; *B = (2, 3) the batched one with two batch dims;
    chunk = 200 or 500 the chunked path."""
    theta, returns, eta, tau, log_q = _reuse(gen, 40, 5, batch, shift=0.1, scale=0.95)
    log_q = log_q.clone()
    log_q[..., 5] -= extra
    ref = _composed(theta, returns, eta, tau, log_q, truncation)
    # the path this case is meant for: b*'s largest softmax weight below ½ only without the extra
    assert (_largest_baseline_weight(theta, eta, tau, ref["lw"]).amax() < 0.5) == (extra == 0.0)
    if extra == 60.0 and truncation is not None:
        assert ref["mask"][..., 5].all() and ref["mask"].sum() == ref["mask"][..., 5].sum()
    rtol = 1e-10 if extra == 0.0 else 1e-7  # the composition rounds b* around a dominant record
    out = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, truncation, chunk, details=details)
    _check_details(out, ref, truncation, details, rtol)


@pytest.mark.parametrize("log_w", [10.0, 20.0])
@pytest.mark.parametrize("chunk", [None, 30])
def test_a_dominant_record_in_one_trial_against_60_digit_arithmetic(gen, log_w, chunk):
    """test_fused.py's 60-digit check, for one trial (*B = ()): the 1-D path's robust branch is
    taken when one record holds most of b*'s mass even though no log-weight is large (the
    one-pass coefficients are off by ~10⁻⁸ at log w = 20 in float64, ~10⁻⁴ at 10 in float32)."""
    theta, returns, eta, tau, log_q = _reuse(gen, 24, 3, (), shift=0.1, scale=0.95, offset=-30.0)
    log_q = log_q.clone()
    log_q[5] = hyper_log_prob(theta, eta, tau)[5] - log_w
    ref_eta, ref_tau, ref_b = _decimal_reference(theta[None], returns[None], eta[None], tau[None], log_q[None])
    for dtype, rtol in ((D64, 1e-12), (torch.float32, 1e-4)):
        args = [x.to(dtype) for x in (theta, returns, eta, tau, log_q)]
        out = fused_iw_pgpe_ob(*args, None, chunk, details=True)
        for x, x_ref in ((out.grad_eta, ref_eta[0]), (out.grad_tau, ref_tau[0])):
            err = ((x.double() - x_ref).abs().max() / x_ref.abs().max()).item()
            assert err < rtol, (dtype, err)
        assert abs(out.baseline.item() - ref_b.item()) < rtol * abs(ref_b.item())


@pytest.mark.parametrize("chunk", [None, 1000])
def test_b_star_is_a_mean_over_each_trials_own_records(gen, chunk):
    """Many trials (*B = (2, 20), and, chunked, 40 trials in one), each the same as the others
    along the second batch dim: the softmax of b* is over the records of one trial (a softmax
    across these trials would give each 1/20)."""
    one = _reuse(gen, 80, 3, (2,), shift=0.05, scale=0.98)
    theta, returns, eta, tau, log_q = (x[:, None].expand(2, 20, *x.shape[1:]).clone() for x in one)
    ref = _composed(theta, returns, eta, tau, log_q)
    assert _largest_baseline_weight(theta, eta, tau, ref["lw"]).amax() < 0.5
    _check_details(fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, None, chunk, details=True), ref, None, True, 1e-10)


@pytest.mark.parametrize("shifts", [(-650.0, 100.0), (-400.0, 400.0)])
@pytest.mark.parametrize("chunk", [None, 150])
def test_trials_whose_log_weights_are_far_apart(gen, shifts, chunk):
    """Trial 0's log-weights ~800 below trial 1's: every shift (max log w, the robust path's
    scale and second-largest logit) is per trial, or trial 0's weights underflow to 0. With
    +100 the one-pass path, with +400 (beyond ¼ of the exp range) the robust one."""
    theta, returns, eta, tau, log_q = _reuse(gen, 40, 5, (2,), shift=0.1, scale=0.95)
    log_q = log_q - torch.tensor(shifts, dtype=D64)[:, None]
    ref = _composed(theta, returns, eta, tau, log_q)
    assert _largest_baseline_weight(theta, eta, tau, ref["lw"]).amax() < 0.5
    out = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, None, chunk, details=True)
    for t in range(2):  # each trial at its own scale (~e^-650 and ~e^400 apart)
        ref_t = {k: v[t] for k, v in ref.items()}
        out_t = type(out)(*(x[t] if isinstance(x, torch.Tensor) else x for x in out))
        _check_details(out_t, ref_t, None, True, 1e-10)


def _overflowing(which, batch):
    """One coordinate, four records with log w = 700, 699, 698, 697 (the robust path) where
    exactly one of ∇η, ∇τ, 1/N Σ w (R − b*) is beyond float64's range: z = ±1 (y = 0, ∇τ = 0)
    with τ = 2⁻⁴⁰ for ∇η; z = 0 (y = −1, ∇η = 0, ∇τ = −mean/τ) with τ = 2⁻⁴⁰ for ∇τ, with
    τ = 2⁴⁰ and returns ~10¹⁰ for the mean coefficient."""
    tau = torch.tensor([2.0**40 if which == "mean_coef" else 2.0**-40], dtype=D64)
    eta = torch.zeros(1, dtype=D64)
    z = torch.tensor([1.0, -1.0, 1.0, -1.0] if which == "grad_eta" else [0.0] * 4, dtype=D64)
    theta = (eta + z * tau)[:, None]
    returns = torch.arange(4, dtype=D64) * (1e10 if which == "mean_coef" else 1.0)
    log_q = hyper_log_prob(theta, eta, tau) - torch.tensor([700.0, 699.0, 698.0, 697.0], dtype=D64)
    args = (theta, returns, eta, tau, log_q)
    return tuple(x.expand(*batch, *x.shape) for x in args)


@pytest.mark.parametrize("which", ["grad_eta", "grad_tau", "mean_coef"])
@pytest.mark.parametrize("batch,chunk", [((), None), ((1,), None), ((2,), None), ((), 2), ((2,), 3)])
@pytest.mark.parametrize("details", [True, False])
def test_the_finite_flag_names_an_overflow_of_any_output(which, batch, chunk, details):
    args = _overflowing(which, batch)
    ref = _composed(*args)
    out = fused_iw_pgpe_ob(*args, None, chunk, details=details)
    assert out.finite is False
    outputs = [("grad_eta", out.grad_eta), ("grad_tau", out.grad_tau)]
    if details:
        outputs.append(("mean_coef", out.mean_coef))
    else:
        assert out.mean_coef is None
    for name, x in outputs:
        assert torch.isinf(x).all() if name == which else torch.isfinite(x).all(), (name, x)
    for name in ("grad_eta", "grad_tau"):  # the same numbers (or infinities) as the composition
        _close(getattr(out, name), ref["g_" + name[5:]], 1e-10)
    _close(out.baseline, ref["b"], 1e-10)


@pytest.mark.parametrize("batch,chunk", [((), None), ((2,), None), ((2,), 100)])
def test_a_log_weight_equal_to_log_c_is_not_truncated(gen, batch, chunk):
    """min{w, c} with w = c exactly: nothing is cut, the mask says so (truncate_log_weights' >)."""
    theta, returns, eta, tau, log_q = _reuse(gen, 30, 4, batch)
    lw = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, None, chunk).log_weights
    x = lw.amax().item()
    c = math.exp(x)
    while math.log(c) < x:
        c = math.nextafter(c, math.inf)
    while math.log(c) > x:
        c = math.nextafter(c, 0.0)
    assert math.log(c) == x and abs(x) > 0.5
    out = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, c, chunk, details=True)
    mask = truncate_log_weights(lw, c)[1]
    assert not mask.any() and torch.equal(out.truncated, mask)


@pytest.mark.parametrize("batch,chunk", [((), None), ((1,), None), ((), 1)])
def test_finite_inputs_near_the_float_range_are_not_sent_back(batch, chunk):
    """log q = ±4·10³⁰⁷ and a return of 1.2·10³⁰⁸, all finite: the finiteness check must not
    overflow (Σ log w and b* − R₀ have opposite signs here), the fused path answers (no None)
    and gives the composition's numbers: b* = the return of the record with the larger weight,
    a zero gradient (every w underflows)."""
    big = 4e307
    theta = torch.tensor([[0.5], [0.5]], dtype=D64)
    eta, tau = torch.zeros(1, dtype=D64), torch.ones(1, dtype=D64)
    log_q = torch.tensor([big, math.nextafter(big, 0.0)], dtype=D64)
    returns = torch.tensor([0.0, 1.2e308], dtype=D64)
    args = tuple(x.expand(*batch, *x.shape) for x in (theta, returns, eta, tau, log_q))
    ref = _composed(*args)
    out = fused_iw_pgpe_ob(*args, None, chunk, details=True)
    _check_details(out, ref, None, True, 1e-12)
    assert torch.equal(out.baseline, returns[1].expand(batch))


@pytest.mark.parametrize("n,d,batch,chunk", [(40, 130, (), 2600), (500, 12, (2,), 4800)])
@pytest.mark.parametrize("extra", [0.0, 60.0])
def test_tiled_chunks_with_two_copies_and_with_several_trials(gen, n, d, batch, chunk, extra):
    """Short rows are tiled k = ⌈256/d⌉ times within a chunk: k = 2 at d = 130 (20 rows a chunk);
    k = 22 at d = 12 for two trials (198 rows a chunk, a shorter tail). With a dominant record
    the second pass over θ tiles the same way."""
    theta, returns, eta, tau, log_q = _reuse(gen, n, d, batch, shift=0.1 / math.sqrt(d), scale=0.99)
    log_q = log_q.clone()
    log_q[..., 5] -= extra
    ref = _composed(theta, returns, eta, tau, log_q)
    out = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, None, chunk, details=True)
    _check_details(out, ref, None, True, 1e-10 if extra == 0.0 else 1e-7)


@pytest.mark.parametrize("batch", [(), (2,)])
@pytest.mark.parametrize("chunk", [None, 5])
def test_one_record(gen, batch, chunk):
    """N = 1 with more coordinates than a chunk holds (one chunk of one row): b* = R₀ and a zero
    gradient, as in the composition."""
    theta, returns, eta, tau, log_q = _reuse(gen, 1, 10, batch)
    out = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, 2.0, chunk, details=True)
    _check_details(out, _composed(theta, returns, eta, tau, log_q, 2.0), 2.0, True, 1e-12)
    assert torch.equal(out.baseline, returns[..., 0])


def test_log_weights_beyond_a_quarter_of_the_exp_range_take_the_robust_path(gen):
    """log w ≈ 690 (exp(690) ≈ 10³⁰⁰), returns ~10⁵⁰, τ ~10¹⁰⁰: each coefficient w (R − b*)
    ~10³⁴⁹ overflows, the estimate (÷ τ) ~10²⁴⁹ does not. The one-pass form multiplies
    exp(max log w)/N into the coefficients first; above ¼ of the dtype's log-range
    (_big_log_weight) the robust path applies it last."""
    theta, returns, eta, tau, log_q = _reuse(gen, 40, 5, (), shift=0.1, scale=0.95)
    s = 1e100
    theta, eta, tau = theta * s, eta * s, tau * s
    log_q = log_q - 5 * math.log(s) - 690.0  # log p(θ|ρ′) of the scaled θ, 690 below
    returns = returns * 1e50
    ref = _composed(theta, returns, eta, tau, log_q)
    assert 600 < ref["lw"].min() and _largest_baseline_weight(theta, eta, tau, ref["lw"]) < 0.5
    out = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q)
    assert torch.isfinite(out.grad_eta).all() and torch.isfinite(out.grad_tau).all()
    for x, x_ref in ((out.grad_eta, ref["g_eta"]), (out.grad_tau, ref["g_tau"]), (out.baseline, ref["b"])):
        _close(x, x_ref, 1e-10)


def test_fused_applicable_rules(gen):
    theta, returns, eta, tau, log_q = _reuse(gen, 20, 3, (2,))
    assert fused_applicable(theta, returns, eta, tau, log_q)
    assert fused_applicable(theta[0], returns[0], eta[0], tau[0], log_q[0])  # one trial, *B = ()
    assert fused_applicable(theta[:, :1], returns[:, :1], eta, tau, log_q[:, :1])  # N = 1
    assert not fused_applicable(theta[:, :0], returns[:, :0], eta, tau, log_q[:, :0])  # N = 0
    two = [x.expand(3, *x.shape) for x in (theta, returns, eta, tau, log_q)]  # *B = (3, 2)
    assert fused_applicable(*two)
    assert not fused_applicable(theta, returns.tolist(), eta, tau, log_q)  # not a tensor
    # one θ of d coordinates with 0-dim η, τ: not the [*B, N, d] layout
    assert not fused_applicable(theta[0, 0], returns[0], eta[0, 0], tau[0, 0], log_q[0])
    # trials that do not match (2 in θ, 3 in η and τ), the coordinates matching
    eta3, tau3 = eta[:1].expand(3, 3), tau[:1].expand(3, 3)
    assert not fused_applicable(theta, returns, eta3, tau3, log_q)
    assert not fused_applicable(theta, returns, eta.clone().requires_grad_(), tau, log_q)
    with torch.no_grad():
        assert fused_applicable(theta, returns, eta.clone().requires_grad_(), tau, log_q)


def test_autograd_flows_through_the_fused_method(gen):
    """method="fused" with an input that needs a gradient takes the composition, whose result
    carries the graph back to it."""
    theta, returns, eta, tau, log_q = _reuse(gen, 1000, 12)
    eta_g = eta.clone().requires_grad_()
    g, _ = iw_pgpe_ob_gradient(theta, returns, eta_g, tau, log_q, 2.0, method="fused")
    assert g.eta.requires_grad
    (grad,) = torch.autograd.grad(g.eta.sum(), eta_g)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_fused_arguments_truncation_below_one_and_one_element_chunks(gen):
    theta, returns, eta, tau, log_q = _reuse(gen, 6, 2, (2,))
    for truncation in (0.5, 2.0):
        ref = _composed(theta, returns, eta, tau, log_q, truncation)
        for chunk in (1, None):
            out = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, truncation, chunk, details=True)
            _check_details(out, ref, truncation, True, 1e-10)
    with pytest.raises(ValueError, match="chunk_elements must be ≥ 1; got 0"):
        fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, None, 0)


def test_the_robust_path_on_a_scale_beyond_exp_709_with_tightly_spread_returns_is_finite(gen):
    """Found while reading the survivors: the robust path's unscale formed exp(scale) alone, which
    overflowed (log w ≈ 720) where the estimate itself is finite (returns ~1e-20): it returned
    ±inf with finite=False, the composition gives ∇η ~ 1e292."""
    theta, returns, eta, tau, log_q = _reuse(gen, 40, 5, (), shift=0.1, scale=0.95)
    log_q = log_q - 720.0
    returns = returns * 1e-20
    out = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, details=True)
    ref = _composed(theta, returns, eta, tau, log_q)
    assert out is not None and out.finite
    assert bool(torch.isfinite(ref["g_eta"]).all()) and float(ref["g_eta"].abs().max()) > 1e250
    torch.testing.assert_close(out.grad_eta, ref["g_eta"], rtol=1e-8, atol=0)
    torch.testing.assert_close(out.grad_tau, ref["g_tau"], rtol=1e-8, atol=0)
