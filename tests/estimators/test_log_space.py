"""Log space to the end: a stale θ with a huge log-weight (log w = 10³, 10⁶) gives no NaN anywhere.

Untruncated, one weight e^{10³} is beyond float64 (and e^{89} beyond float32). The thesis'
IW-PGPE-OB (Thm 4.2) is still finite there: b* is the dominant record's return R_k up to
O(w_m²/w_k²), its coefficient w_k (R_k − b*) is O(w_m²/w_k), and the estimate is carried by the
other records,

    ∇ρĴ → 1/N Σ_{n≠k} wₙ (Rₙ − R_k) ∇ρ log p(θₙ|ρ)    (exactly, in floating point, at log w_k ≥ 10³),

which is the reference below (the library's own pgpe_gradient on the other records with b = R_k).
Truncated (c = 2) the weights are ≤ 2 and the reference is the float64 composition. Without a
baseline (IW-PGPE) the estimate itself overflows: ±inf with the sign of R_k ∇ log p(θ_k|ρ),
never NaN.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from pgpe_rl.distributions import GaussianHyperPolicy
from pgpe_rl.estimators import (
    advantage_coefficients,
    hyper_log_prob,
    hyper_score,
    iw_pgpe_gradient,
    iw_pgpe_ob_gradient,
    log_importance_weights,
    pgpe_gradient,
    pgpe_optimal_baseline,
    pgpe_optimal_baseline_per_coordinate,
    truncate_log_weights,
)
from pgpe_rl.estimators._fused import fused_iw_pgpe_ob
from pgpe_rl.objectives import PGPELoss

# every case under both forms of the one pass over chunked records (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("fused_backend")

D64 = torch.float64
LOG_W = [1e3, 1e6]
DTYPES = [torch.float32, torch.float64]
K = 3  # the stale record


def _records(gen, n, d, batch, log_w):
    """Float64 records drawn near ρ, with record K of every trial given log w = ``log_w`` (its
    recorded log q set to log p(θ_K|ρ) − log_w)."""
    eta = torch.randn(*batch, d, generator=gen, dtype=D64)
    tau = 0.5 + torch.rand(*batch, d, generator=gen, dtype=D64)
    eta_p = eta + 0.2 * tau * torch.randn(*batch, d, generator=gen, dtype=D64)
    tau_p = tau * 1.1
    theta = eta_p.unsqueeze(-2) + tau_p.unsqueeze(-2) * torch.randn(*batch, n, d, generator=gen, dtype=D64)
    log_q = hyper_log_prob(theta, eta_p, tau_p)
    log_q[..., K] = hyper_log_prob(theta, eta, tau)[..., K] - log_w
    returns = torch.randn(*batch, n, generator=gen, dtype=D64) - (theta - 0.5).square().mean(-1)
    return theta, returns, eta, tau, log_q


def _limit(theta, returns, eta, tau, log_q):
    """1/N Σ_{n≠K} wₙ (Rₙ − R_K) ∇ log p(θₙ|ρ), float64, and b* = R_K."""
    n = theta.shape[-2]
    keep = [i for i in range(n) if i != K]
    lw = log_importance_weights(theta[..., keep, :], eta, tau, log_q[..., keep])
    r_k = returns[..., K]
    g = pgpe_gradient(theta[..., keep, :], returns[..., keep], eta, tau, r_k, lw)
    return g.eta * (n - 1) / n, g.tau * (n - 1) / n, r_k


def _cast(xs, dtype):
    return [x.to(dtype) for x in xs]


def _close(x, ref, rtol):
    assert torch.isfinite(x).all(), x
    err = ((x.double() - ref).abs().max() / ref.abs().max()).item()
    assert err < rtol, err


TOL = {torch.float32: 2e-4, torch.float64: 1e-10}


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("log_w", LOG_W)
@pytest.mark.parametrize("method,chunk", [("composed", None), ("fused", None), ("fused", 300)])
def test_untruncated_iw_pgpe_ob_is_the_limit_without_the_stale_record(gen, dtype, log_w, method, chunk):
    recs = _records(gen, 200, 5, (2,), log_w)
    ref_eta, ref_tau, ref_b = _limit(*recs)
    g, b = iw_pgpe_ob_gradient(*_cast(recs, dtype), method=method, chunk_elements=chunk)
    _close(g.eta, ref_eta, TOL[dtype])
    _close(g.tau, ref_tau, TOL[dtype])
    torch.testing.assert_close(b.double(), ref_b, rtol=0, atol=TOL[dtype] * ref_b.abs().max().item())


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", ["share", "dominant", "beyond range", "exp(m) overflows"])
@pytest.mark.parametrize("odd_trial", [0, 1])
@pytest.mark.parametrize("chunk", [None, 300])
def test_one_odd_trial_leaves_every_trial_exact(gen, dtype, case, odd_trial, chunk):
    """Three trials, one of them (not the last) odd, the others ordinary. The fused estimate of
    every trial is the float64 composition's: the checks for a dominant record and for a large
    log-weight look at every trial. The odd trial's stale record K has log w = 10 (b*'s share
    1 − 10⁻⁶: the one-pass coefficients lose the others' share in float32), 30 (share 1 − 10⁻²⁰)
    or 10³ (beyond the dtype's range); or every record of it has log w ≈ 100 with returns ×
    10⁻¹⁰, so that exp(m) overflows float32 while the estimate does not."""
    recs = list(_records(gen, 200, 5, (3,), 0.0))  # record K at log w = 0, an ordinary weight
    theta, eta, tau, log_q = recs[0], recs[2], recs[3], recs[4]
    if case == "exp(m) overflows":
        log_q[odd_trial] -= 100.0
        recs[1] = recs[1].clone()
        recs[1][odd_trial] *= 1e-10
    else:
        log_w = {"share": 10.0, "dominant": 30.0, "beyond range": 1e3}[case]
        log_q[odd_trial, K] = hyper_log_prob(theta[odd_trial, K][None], eta[odd_trial], tau[odd_trial])[0] - log_w
    ref, ref_b = iw_pgpe_ob_gradient(*recs, method="composed")
    g, b = iw_pgpe_ob_gradient(*_cast(recs, dtype), method="fused", chunk_elements=chunk)
    for t in range(3):
        _close(g.eta[t], ref.eta[t], TOL[dtype])
        _close(g.tau[t], ref.tau[t], TOL[dtype])
    torch.testing.assert_close(b.double(), ref_b, rtol=0, atol=TOL[dtype] * ref_b.abs().max().item())


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("log_w", LOG_W)
@pytest.mark.parametrize("method,chunk", [("composed", None), ("fused", None), ("fused", 300)])
def test_truncated_iw_pgpe_ob_is_the_float64_composition(gen, dtype, log_w, method, chunk):
    recs = _records(gen, 200, 5, (2,), log_w)
    ref, ref_b = iw_pgpe_ob_gradient(*recs, truncation=2.0, method="composed")
    g, b = iw_pgpe_ob_gradient(*_cast(recs, dtype), truncation=2.0, method=method, chunk_elements=chunk)
    _close(g.eta, ref.eta, TOL[dtype])
    _close(g.tau, ref.tau, TOL[dtype])
    assert torch.isfinite(b).all()


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("log_w", LOG_W)
def test_the_pieces_of_the_composition(gen, dtype, log_w):
    """b* is R_K exactly, the coefficients have no NaN (the stale one is 0), and every other
    baseline form stays NaN-free."""
    theta, returns, eta, tau, log_q = _cast(_records(gen, 40, 4, (2,), log_w), dtype)
    lw = log_importance_weights(theta, eta, tau, log_q)
    assert torch.isfinite(lw).all() and lw[..., K].min() > 0.99 * log_w
    b = pgpe_optimal_baseline(theta, returns, eta, tau, lw)
    assert torch.equal(b, returns[..., K])
    c_eta, c_tau = advantage_coefficients(returns, b, lw)
    assert not c_eta.isnan().any() and torch.equal(c_eta[..., K, 0], torch.zeros_like(b))
    b_eta, b_tau = pgpe_optimal_baseline_per_coordinate(theta, returns, eta, tau, lw)
    assert torch.equal(b_eta, returns[..., K, None, None].expand_as(b_eta))
    g = pgpe_gradient(theta, returns, eta, tau, (b_eta, b_tau), lw)
    assert torch.isfinite(g.eta).all() and torch.isfinite(g.tau).all()
    for loo in (False, True):  # leave-one-out: the stale record's own b₋ₖ is not R_K, w_k (R_k − b₋ₖ) overflows
        b = pgpe_optimal_baseline(theta, returns, eta, tau, lw, leave_one_out=loo)
        g = pgpe_gradient(theta, returns, eta, tau, b, lw)
        assert not g.eta.isnan().any() and not g.tau.isnan().any()


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("log_w", LOG_W)
def test_iw_pgpe_without_a_baseline_overflows_to_signed_infinity(gen, dtype, log_w):
    recs = _records(gen, 40, 4, (2,), log_w)
    theta, returns, eta, tau, log_q = _cast(recs, dtype)
    g = iw_pgpe_gradient(theta, returns, eta, tau, log_q)
    f_eta, f_tau = hyper_score(theta, eta, tau)
    for x, f in ((g.eta, f_eta), (g.tau, f_tau)):
        sign = torch.sign(returns[..., K, None] * f[..., K, :])
        assert not x.isnan().any()
        assert torch.equal(x, sign * math.inf)
    g = iw_pgpe_gradient(theta, returns, eta, tau, log_q, truncation=2.0)
    assert torch.isfinite(g.eta).all() and torch.isfinite(g.tau).all()
    # self-normalised weights are ≤ N: finite, and the float64 composition is the reference
    g = iw_pgpe_gradient(theta, returns, eta, tau, log_q, self_normalize=True)
    ref = iw_pgpe_gradient(*recs, self_normalize=True)
    _close(g.eta, ref.eta, TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("log_w", LOG_W)
def test_fused_diagnostics_with_a_stale_record(gen, dtype, log_w):
    recs = _cast(_records(gen, 200, 5, (2,), log_w), dtype)
    for truncation in (None, 2.0):
        out = fused_iw_pgpe_ob(*recs, truncation=truncation, details=True)
        assert out.finite
        lw, mask = truncate_log_weights(log_importance_weights(*recs[:1], recs[2], recs[3], recs[4]), truncation)
        if truncation is None:
            assert out.truncated is None
            torch.testing.assert_close(out.ess, torch.ones_like(out.ess))  # one weight holds everything
        else:
            assert torch.equal(out.truncated, mask) and bool(mask[..., K].all())
        assert torch.isfinite(out.mean_coef).all()


def _loss_records(recs):
    theta, returns, eta, tau, log_q = recs
    td = TensorDict({"theta": theta, "return": returns, "sample_log_prob": log_q}, batch_size=theta.shape[:-1])
    return td, GaussianHyperPolicy(eta, tau)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("log_w", LOG_W)
@pytest.mark.parametrize("n,d", [(40, 4), (1000, 6)])  # the composed path and the fused one (n·d ≥ 4096)
@pytest.mark.parametrize("truncation", [None, 2.0])
def test_pgpe_loss_iw_pgpe_ob_has_no_nan(gen, dtype, log_w, n, d, truncation):
    """PGPELoss(weighting="importance") — the thesis' IW-PGPE-OB — untruncated and truncated."""
    recs = _records(gen, n, d, (2,), log_w)
    td, hp = _loss_records(_cast(recs, dtype))
    out = PGPELoss(hp, baseline="optimal", weighting="importance", truncation=truncation)(td)
    out["loss_pgpe"].backward()
    for key in ("loss_pgpe", "baseline", "ess", "max_log_weight", "frac_truncated", "grad_norm"):
        assert torch.isfinite(out[key]).all(), key
    if truncation is None:
        ref_eta, ref_tau, ref_b = _limit(*recs)
        assert torch.equal(out["max_weight"], torch.full_like(out["max_weight"], math.inf))  # e^{log w}, not NaN
        torch.testing.assert_close(out["baseline"].double(), ref_b, rtol=0, atol=TOL[dtype] * ref_b.abs().max().item())
    else:
        ref, _ = iw_pgpe_ob_gradient(*recs, truncation=truncation, method="composed")
        ref_eta, ref_tau = ref.eta, ref.tau
        assert (out["frac_truncated"] >= 1 / n).all()
    _close(-hp.eta.grad, ref_eta, TOL[dtype])
    _close(-hp.tau.grad, ref_tau, TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kwargs", [
    dict(baseline="optimal_per_coordinate"),
    dict(baseline="optimal", symmetric=True),
    dict(baseline="optimal", natural=True),
    dict(baseline="optimal", shaping="centered_rank"),
    dict(baseline="optimal", self_normalize=True),
    dict(baseline="optimal", leave_one_out=True),
    dict(baseline="none"),
])
def test_pgpe_loss_other_options_have_no_nan(gen, dtype, kwargs):
    """Every other option with importance weights at log w = 10³: no NaN in the loss, its
    gradient or the diagnostics (±inf where the estimate itself overflows: no baseline, or the
    leave-one-out baseline of the stale record)."""
    recs = _records(gen, 40, 4, (2,), 1e3)
    td, hp = _loss_records(_cast(recs, dtype))
    out = PGPELoss(hp, weighting="importance", **kwargs)(td)
    out["loss_pgpe"].backward()
    for x in (out["loss_pgpe"], out["baseline"], out["ess"], out["grad_norm"], hp.eta.grad, hp.tau.grad):
        assert not x.isnan().any()
    if kwargs.get("baseline") != "none" and not kwargs.get("leave_one_out"):
        assert torch.isfinite(hp.eta.grad).all() and torch.isfinite(out["loss_pgpe"])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("chunk", [None, 300])
def test_two_stale_records_overflow_without_nan(gen, dtype, chunk):
    """Two records at log w = 10³ with different returns: the estimate itself is ~e^{10³}, so
    ±inf; a coordinate where every θ equals η has an estimate of exactly 0 for η (Σ c z = 0),
    which must stay 0 and not become 0 · inf."""
    theta, returns, eta, tau, log_q = _records(gen, 200, 5, (2,), 1e3)
    theta[..., 2] = eta[..., None, 2]  # z = 0 in coordinate 2
    log_q = log_q.clone()
    log_q[..., K + 1] = hyper_log_prob(theta, eta, tau)[..., K + 1] - 1e3
    log_q[..., K] = hyper_log_prob(theta, eta, tau)[..., K] - 1e3
    args = _cast((theta, returns, eta, tau, log_q), dtype)
    for method in ("fused", "composed"):
        g, b = iw_pgpe_ob_gradient(*args, method=method, chunk_elements=chunk)
        assert not g.eta.isnan().any() and not g.tau.isnan().any() and torch.isfinite(b).all()
        assert torch.equal(g.eta[..., 2], torch.zeros_like(b)) and g.eta.isinf().any()
    td, hp = _loss_records(args)
    out = PGPELoss(hp, baseline="optimal", weighting="importance")(td)
    out["loss_pgpe"].backward()
    for x in (out["loss_pgpe"], out["grad_norm"], hp.eta.grad, hp.tau.grad):
        assert not x.isnan().any()
