"""The fused one-pass IW-PGPE-OB (``iw_pgpe_ob_gradient(method="fused")``) against the composition
of log_importance_weights, truncate_log_weights, pgpe_optimal_baseline and pgpe_gradient."""

from __future__ import annotations

import math

import pytest
import torch

from pgpe_rl.estimators import (
    RhoGradient,
    hyper_log_prob,
    hyper_score,
    iw_pgpe_ob_gradient,
    log_importance_weights,
    pgpe_gradient,
    pgpe_optimal_baseline,
    truncate_log_weights,
)
from pgpe_rl.estimators._fused import fused_iw_pgpe_ob

# every case under both forms of the one pass over chunked records (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("fused_backend")

D64 = torch.float64


def _reuse(gen, n, d, batch=(), dtype=D64, shift=0.3, scale=0.9, offset=0.0, eta_scale=1.0):
    """Records drawn from ρ′, a target ρ away from it, returns with an optional common offset."""
    eta_p = eta_scale * torch.randn(*batch, d, generator=gen, dtype=dtype)
    tau_p = 0.5 + torch.rand(*batch, d, generator=gen, dtype=dtype)
    theta = eta_p.unsqueeze(-2) + tau_p.unsqueeze(-2) * torch.randn(*batch, n, d, generator=gen, dtype=dtype)
    log_q = hyper_log_prob(theta, eta_p, tau_p)
    eta = eta_p + shift * tau_p * torch.randn(*batch, d, generator=gen, dtype=dtype)
    tau = tau_p * scale
    returns = offset + torch.randn(*batch, n, generator=gen, dtype=dtype) - (theta - eta_p.unsqueeze(-2)).square().mean(-1)
    return theta, returns, eta, tau, log_q


def _assert_same(fast, ref, rtol=1e-10):
    (g, b), (g_ref, b_ref) = fast, ref
    for x, x_ref in ((g.eta, g_ref.eta), (g.tau, g_ref.tau)):
        scale = x_ref.abs().amax().clamp_min(1e-300)
        torch.testing.assert_close(x, x_ref, rtol=rtol, atol=rtol * scale.item())
    torch.testing.assert_close(b, b_ref, rtol=rtol, atol=rtol * (1.0 + b_ref.abs().amax().item()))


# chunk_elements: None = the default (one chunk for these sizes: the whole-tensor path); small
# values force the chunked path with several chunks, a shorter last chunk, and (d = 12, 13 with
# 4096) the tiling of short rows with a tail.
SHAPES = [(1, 3, ()), (7, 1, ()), (50, 12, ()), (1000, 12, ()), (5000, 12, ()), (300, 5, (2,)), (257, 13, (2, 3)), (40, 300, (2,))]


@pytest.mark.parametrize("n,d,batch", SHAPES)
@pytest.mark.parametrize("truncation", [None, 2.0])
@pytest.mark.parametrize("chunk", [None, 4096, 97])
def test_fused_equals_the_composition(gen, n, d, batch, truncation, chunk):
    theta, returns, eta, tau, log_q = _reuse(gen, n, d, batch)
    ref = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, truncation, method="composed")
    fast = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, truncation, method="fused", chunk_elements=chunk)
    _assert_same(fast, ref)
    out = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, truncation, chunk)
    lw_ref, _ = truncate_log_weights(log_importance_weights(theta, eta, tau, log_q), truncation)
    torch.testing.assert_close(out[3], lw_ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("chunk", [None, 512])
def test_fused_is_accurate_where_the_composition_cancels(gen, chunk):
    """Returns with a large common offset (the decomposition Σ wR′x − b′Σ wx centres them), and
    η far from 0 with small τ (z is formed from the difference θ − η, never from θ/τ − η/τ)."""
    theta, returns, eta, tau, log_q = _reuse(gen, 400, 6, (2,), offset=-1e4, eta_scale=300.0)
    ref = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, 2.0, method="composed")
    _assert_same(iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, 2.0, method="fused", chunk_elements=chunk), ref, 1e-9)


def test_float32_fused_is_close_to_float64(gen):
    theta, returns, eta, tau, log_q = _reuse(gen, 3000, 100, shift=0.05, scale=0.98)
    ref = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, 2.0, method="composed")
    args32 = [x.float() for x in (theta, returns, eta, tau, log_q)]
    for chunk in (None, 20_000):
        g, b = iw_pgpe_ob_gradient(*args32, 2.0, method="fused", chunk_elements=chunk)
        assert g.eta.dtype == torch.float32
        for x, x_ref in ((g.eta, ref[0].eta), (g.tau, ref[0].tau)):
            assert ((x.double() - x_ref).abs().max() / x_ref.abs().max()).item() < 1e-3
        assert abs(b.item() - ref[1].item()) < 1e-3 * (1 + abs(ref[1].item()))


def test_auto_takes_the_composition_below_the_threshold_and_the_fused_path_above(gen):
    small = _reuse(gen, 20, 12, (3,))
    ref = iw_pgpe_ob_gradient(*small, 2.0, method="composed")
    auto = iw_pgpe_ob_gradient(*small, 2.0)
    assert torch.equal(auto[0].eta, ref[0].eta) and torch.equal(auto[0].tau, ref[0].tau) and torch.equal(auto[1], ref[1])
    big = _reuse(gen, 1000, 12)
    auto, fused = iw_pgpe_ob_gradient(*big, 2.0), iw_pgpe_ob_gradient(*big, 2.0, method="fused")
    assert torch.equal(auto[0].eta, fused[0].eta) and torch.equal(auto[1], fused[1])
    with pytest.raises(ValueError, match="method must be"):
        iw_pgpe_ob_gradient(*big, method="fast")


def test_rho_prime_equal_rho_gives_pgpe_ob(gen):
    theta, returns, _, _, _ = _reuse(gen, 2000, 12, (2,))
    eta, tau = theta.mean(-2), theta.std(-2)
    log_q = hyper_log_prob(theta, eta, tau)
    (g, b), lw = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, method="fused"), None
    b_ref = pgpe_optimal_baseline(theta, returns, eta, tau)
    _assert_same((g, b), (pgpe_gradient(theta, returns, eta, tau, b_ref), b_ref))
    lw = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q)[3]
    assert lw.abs().max() < 1e-12


@pytest.mark.parametrize("chunk", [None, 300])
def test_all_equal_returns_give_an_exactly_zero_gradient(gen, chunk):
    theta, returns, eta, tau, log_q = _reuse(gen, 500, 12, (2,), dtype=torch.float32)
    returns = torch.full_like(returns, -17.43)
    g, b = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, 2.0, method="fused", chunk_elements=chunk)
    assert torch.equal(g.eta, torch.zeros_like(g.eta)) and torch.equal(g.tau, torch.zeros_like(g.tau))
    assert torch.equal(b, torch.full_like(b, -17.43))


@pytest.mark.parametrize("chunk", [None, 40_000])
@pytest.mark.parametrize("shift,scale", [(0.2, 0.97), (0.02, 0.995)])
def test_high_dimensional_float32_weights_stay_finite(gen, chunk, shift, scale):
    """d = 10⁴, float32 (RELIABILITY.md): log q ≈ −1.4·10⁴, a density ratio would be 0/0; the
    fused path stays finite and agrees with float64. With the larger move of ρ (log w ≈ −200 ±
    50) the gradient itself, of size exp(max log w), is below float32's range and comes out as
    (finite) zeros in both forms, while b*, a ratio, is still right."""
    d, n = 10_000, 20
    eta_p, tau_p = torch.zeros(d, dtype=D64), torch.ones(d, dtype=D64)
    theta = eta_p + tau_p * torch.randn(n, d, generator=gen, dtype=D64)
    log_q = hyper_log_prob(theta, eta_p, tau_p)
    eta, tau = eta_p + shift, tau_p * scale
    returns = torch.randn(n, generator=gen, dtype=D64)
    args32 = [x.float() for x in (theta, returns, eta, tau, log_q)]
    lw64 = log_importance_weights(theta, eta, tau, log_q)
    for truncation in (None, 2.0):
        ref = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, truncation, method="composed")
        g, b = iw_pgpe_ob_gradient(*args32, truncation, method="fused", chunk_elements=chunk)
        assert torch.isfinite(g.eta).all() and torch.isfinite(g.tau).all() and torch.isfinite(b)
        # float32 log-weights of magnitude ~10⁴ carry errors of ~10⁻³: compare at that level
        assert abs(b.item() - ref[1].item()) < 2e-2 * (1 + abs(ref[1].item()))
        if lw64.max() > -60:  # the gradient is representable in float32
            for x, x_ref in ((g.eta, ref[0].eta), (g.tau, ref[0].tau)):
                assert ((x.double() - x_ref).abs().max() / x_ref.abs().max()).item() < 2e-2
        else:
            assert g.eta.abs().max() < 1e-30 and ref[0].eta.abs().max() < 1e-30


def test_stale_sample_with_huge_log_weight(gen):
    theta, returns, eta, tau, log_q = _reuse(gen, 600, 12, (2,))
    log_q = log_q.clone()
    log_q[0, 3] -= 5000.0  # a stale θ whose recorded density is tiny: log w ≈ +5000
    for chunk in (None, 1000):
        # truncated: finite, and the same as the composition
        fast = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, 2.0, method="fused", chunk_elements=chunk)
        assert torch.isfinite(fast[0].eta).all() and torch.isfinite(fast[0].tau).all()
        _assert_same(fast, iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, 2.0, method="composed"))
        # untruncated: exp(5000) overflows, but b* absorbs the stale record (its coefficient is
        # ~0) and the estimate is finite in both forms (tests/estimators/test_log_space.py)
        fast = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, method="fused", chunk_elements=chunk)
        assert torch.isfinite(fast[0].eta).all() and torch.isfinite(fast[0].tau).all()
        _assert_same(fast, iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, method="composed"))


def _decimal_reference(theta, returns, eta, tau, log_q, truncation=None, digits=60):
    """IW-PGPE-OB (Thm 4.2) in 60-digit decimal arithmetic from the float64 log-weights and scores
    of the library: w = exp(log w), b* = Σ w² ‖f‖² R / Σ w² ‖f‖², ∇ = 1/N Σ w (R − b*) f."""
    import decimal

    D = decimal.Decimal
    lw, _ = truncate_log_weights(log_importance_weights(theta, eta, tau, log_q), truncation)
    f_eta, f_tau = hyper_score(theta, eta, tau)
    q = f_eta.square().sum(-1) + f_tau.square().sum(-1)
    n, d = theta.shape[-2:]
    out = []
    with decimal.localcontext(decimal.Context(prec=digits)):
        for t in range(theta.shape[0]):
            w = [D(float(x)).exp() for x in lw[t]]
            r = [D(float(x)) for x in returns[t]]
            qq = [D(float(x)) for x in q[t]]
            b = sum(wi * wi * qi * ri for wi, qi, ri in zip(w, qq, r)) / sum(wi * wi * qi for wi, qi in zip(w, qq))
            c = [wi * (ri - b) for wi, ri in zip(w, r)]
            g = [[float(sum(c[k] * D(float(f[t, k, i])) for k in range(n)) / n) for i in range(d)] for f in (f_eta, f_tau)]
            out.append((g, float(b)))
    g_eta = torch.tensor([o[0][0] for o in out], dtype=D64)
    g_tau = torch.tensor([o[0][1] for o in out], dtype=D64)
    return g_eta, g_tau, torch.tensor([o[1] for o in out], dtype=D64)


@pytest.mark.parametrize("log_w", [4.0, 10.0, 20.0, 40.0, 300.0])
@pytest.mark.parametrize("chunk", [None, 30])
@pytest.mark.parametrize("truncation", [None, 2.0])
def test_a_dominant_record_against_60_digit_arithmetic(gen, log_w, chunk, truncation):
    """One record holds most of b*'s mass (log w above the others by ``log_w``): the one-pass
    coefficients (centred at R₀) would lose the other records' share to a rounding error of the
    dominant one (relative error ~ w_k/w_others · eps) and the composition forms w_k (R_k − b*)
    from a rounded b*; the fused path's robust coefficients are accurate to ~eps throughout,
    against an exact (60-digit) evaluation of the same float64 inputs. 30 elements a chunk:
    several chunks and the second pass; 300 in float64 is beyond its exp range ÷ 4."""
    theta, returns, eta, tau, log_q = _reuse(gen, 24, 3, (2,), shift=0.1, scale=0.95, offset=-30.0)
    log_q = log_q.clone()
    log_q[:, 5] = hyper_log_prob(theta, eta, tau)[:, 5] - log_w
    ref_eta, ref_tau, ref_b = _decimal_reference(theta, returns, eta, tau, log_q, truncation)
    for dtype, rtol in ((D64, 1e-12), (torch.float32, 1e-4)):
        args = [x.to(dtype) for x in (theta, returns, eta, tau, log_q)]
        g, b = iw_pgpe_ob_gradient(*args, truncation, method="fused", chunk_elements=chunk)
        for x, x_ref in ((g.eta, ref_eta), (g.tau, ref_tau)):
            err = ((x.double() - x_ref).abs().max() / x_ref.abs().max()).item()
            assert err < rtol, (dtype, err)
        assert ((b.double() - ref_b).abs() / ref_b.abs()).max().item() < rtol


def test_fused_details_are_those_of_the_composition(gen):
    """What the loss module reads besides the estimate: the truncation mask, 1/N Σ w (R − b*),
    Kish's ESS, on the one-chunk, the chunked and the robust paths."""
    from pgpe_rl.estimators import advantage_coefficients, effective_sample_size

    theta, returns, eta, tau, log_q = _reuse(gen, 400, 12, (2,))
    dominated = log_q.clone()
    dominated[1, 7] -= 60.0
    for lq in (log_q, dominated):
        for truncation in (None, 2.0):
            lw, mask = truncate_log_weights(log_importance_weights(theta, eta, tau, lq), truncation)
            b = pgpe_optimal_baseline(theta, returns, eta, tau, lw)
            c, _ = advantage_coefficients(returns, b, lw)
            for chunk in (None, 500):
                out = fused_iw_pgpe_ob(theta, returns, eta, tau, lq, truncation, chunk, details=True)
                assert out.finite
                if truncation is None:
                    assert out.truncated is None
                else:
                    assert torch.equal(out.truncated, mask)
                torch.testing.assert_close(out.ess, effective_sample_size(lw), rtol=1e-12, atol=0)
                torch.testing.assert_close(out.mean_coef, c[..., 0].mean(-1), rtol=1e-10, atol=1e-12)
                plain = fused_iw_pgpe_ob(theta, returns, eta, tau, lq, truncation, chunk)
                assert plain.truncated is None and plain.mean_coef is None and plain.ess is None
                assert torch.equal(plain.grad_eta, out.grad_eta)


def _corrupt(theta, returns, eta, tau, log_q, what):
    theta, returns, eta, tau, log_q = (x.clone() for x in (theta, returns, eta, tau, log_q))
    if what == "theta_nan":
        theta[1, 5, 2] = math.nan
    elif what == "theta_inf":
        theta[0, 7, 0] = math.inf
    elif what == "eta_nan":
        eta[1, 3] = math.nan
    elif what == "tau_zero":
        tau[0, 4] = 0.0
    elif what == "tau_negative":
        tau[1, 0] = -0.3
    elif what == "return_nan":
        returns[1, 9] = math.nan
    elif what == "return_inf":
        returns[0, 0] = -math.inf
    elif what == "log_q_inf":
        log_q[1, 2] = math.inf
    elif what == "log_q_minus_inf":
        log_q[0, 11] = -math.inf
    return theta, returns, eta, tau, log_q


@pytest.mark.parametrize(
    "what,match",
    [
        ("theta_nan", r"theta contains a non-finite value nan at index \(1, 5, 2\)"),
        ("theta_inf", r"theta contains a non-finite value inf at index \(0, 7, 0\)"),
        ("eta_nan", r"eta contains a non-finite value nan at index \(1, 3\)"),
        ("tau_zero", r"tau must be > 0 everywhere"),
        ("tau_negative", r"tau must be > 0 everywhere"),
        ("return_nan", r"returns contains a non-finite value nan at index \(1, 9\)"),
        ("return_inf", r"returns contains a non-finite value -inf at index \(0, 0\)"),
        ("log_q_inf", r"sample_log_prob contains a non-finite value inf at index \(1, 2\)"),
        ("log_q_minus_inf", r"sample_log_prob contains a non-finite value -inf at index \(0, 11\)"),
    ],
)
@pytest.mark.parametrize("truncation", [None, 2.0])
@pytest.mark.parametrize("chunk", [None, 500])
def test_bad_inputs_raise_the_composition_errors(gen, what, match, truncation, chunk):
    """The fused path skips the passes that check θ; every bad input still ends in the same error."""
    args = _corrupt(*_reuse(gen, 300, 12, (2,)), what)
    with pytest.raises(ValueError, match=match):
        iw_pgpe_ob_gradient(*args, truncation, method="composed")
    with pytest.raises(ValueError, match=match):
        iw_pgpe_ob_gradient(*args, truncation, method="fused", chunk_elements=chunk)


def test_shape_errors_and_bad_truncation_are_those_of_the_composition(gen):
    theta, returns, eta, tau, log_q = _reuse(gen, 300, 12, (2,))
    with pytest.raises(ValueError, match=r"sample_log_prob must have shape \[\*B, N\] = \[2, 300\]"):
        iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q[:, :7], method="fused")
    with pytest.raises(ValueError, match=r"returns must have shape \[\*B, N\] = \[2, 300\]"):
        iw_pgpe_ob_gradient(theta, returns[0], eta, tau, log_q, method="fused")
    with pytest.raises(ValueError, match="eta and tau must have the same shape"):
        iw_pgpe_ob_gradient(theta, returns, eta, tau[0], log_q, method="fused")
    with pytest.raises(ValueError, match="truncation c must be > 0"):
        iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, 0.0, method="fused")


def test_inputs_that_need_autograd_or_mixed_dtypes_take_the_composition(gen):
    theta, returns, eta, tau, log_q = _reuse(gen, 1000, 12)
    ref = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, 2.0, method="composed")
    eta_g = eta.clone().requires_grad_()
    g, b = iw_pgpe_ob_gradient(theta, returns, eta_g, tau, log_q, 2.0, method="fused")
    assert torch.equal(g.eta.detach(), ref[0].eta) and torch.equal(b.detach(), ref[1])
    g, b = iw_pgpe_ob_gradient(theta, returns.float(), eta, tau, log_q, 2.0, method="fused")
    torch.testing.assert_close(g.eta, ref[0].eta, rtol=1e-5, atol=1e-7)


def test_non_contiguous_records(gen):
    theta, returns, eta, tau, log_q = _reuse(gen, 600, 12, (2,))
    ref = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, 2.0, method="composed")
    theta_t = theta.transpose(-1, -2).contiguous().transpose(-1, -2)  # same values, column-major
    for chunk in (None, 1000):
        _assert_same(iw_pgpe_ob_gradient(theta_t, returns, eta, tau, log_q, 2.0, method="fused", chunk_elements=chunk), ref)


@pytest.mark.parametrize("threads_by", ["region", "pool"])
@pytest.mark.parametrize("n,d,batch", [(1100, 17, (3,)), (23 * 256 - 100, 3, ())])
def test_the_compiled_pass_gives_the_same_bits_on_any_number_of_threads(gen, monkeypatch, n, d, batch, threads_by):
    """Its chunks are independent and each is done by one serial call: 1, 2 and 3 threads agree
    exactly, with the threads as one parallel region of numba's threading layer and as the
    module's thread pool (two threads take a range from its two ends and meet where their
    speeds put them; several trials, several chunks each, a short last chunk; one trial of 23
    chunks, an odd count)."""
    from pgpe_rl.estimators import _fused_numba

    if threads_by == "pool":
        monkeypatch.setattr(_fused_numba, "_REGION", False)
    _assert_same_bits(_passes_on_threads((1, 2, 3), _reuse(gen, n, d, batch, dtype=torch.float32)))


def _passes_on_threads(counts, records, check=None) -> list:
    """The compiled pass (``fused_iw_pgpe_ob``, details, chunks of 4096 elements) on ``records``
    once per torch thread count in ``counts``, then ``check(count)``; torch's count restored."""
    threads = torch.get_num_threads()
    outs = []
    try:
        for k in counts:
            torch.set_num_threads(k)
            outs.append(fused_iw_pgpe_ob(*records, 2.0, 4096, details=True, backend="numba"))
            if check is not None:
                check(k)
    finally:
        torch.set_num_threads(threads)
    return outs


def _assert_same_bits(outs: list) -> None:
    for out in outs[1:]:
        for a, b in zip(out, outs[0]):
            if isinstance(a, torch.Tensor):
                assert torch.equal(a, b)


def _pass_in_child(queue) -> None:  # a forked child: the pass on 2 threads, its result back
    torch.set_num_threads(2)
    theta, returns, eta, tau, log_q = _reuse(torch.Generator().manual_seed(3), 23 * 256 - 100, 3, dtype=torch.float32)
    out = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, 2.0, 4096, details=True, backend="numba")
    queue.put([t.numpy().tobytes() for t in (out.grad_eta, out.grad_tau, out.baseline, out.log_weights)])  # bytes: no shared memory


def test_the_compiled_pass_runs_in_a_fork_of_a_process_that_ran_it_in_parallel(monkeypatch):
    """GNU OpenMP is not fork-safe: a forked child of a process whose pass ran as an OpenMP
    region takes the module's thread pool (numba would stop the child at its first region), and
    gives the parent's bits. The first region (made again here, whatever ran before) also leaves
    the environment as it found it (the wait policy it sets is read once, as numba's OpenMP
    library loads)."""
    import multiprocessing
    import os

    from pgpe_rl.estimators import _fused_numba

    monkeypatch.setattr(_fused_numba, "_REGION", None)
    before = os.environ.get("OMP_WAIT_POLICY")
    (out,) = _passes_on_threads((2,), _reuse(torch.Generator().manual_seed(3), 23 * 256 - 100, 3, dtype=torch.float32))
    assert os.environ.get("OMP_WAIT_POLICY") == before
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_pass_in_child, args=(queue,))
    child.start()
    got = queue.get(timeout=120)
    child.join(60)
    assert child.exitcode == 0
    assert got == [t.numpy().tobytes() for t in (out.grad_eta, out.grad_tau, out.baseline, out.log_weights)]


def test_the_pass_takes_the_thread_pool_where_no_parallel_region_runs(gen, monkeypatch):
    """Where numba's parallel region fails to compile or to launch (no threading layer), the
    first pass on several threads falls back to the module's thread pool, and so do the later
    ones: the same bits as on one thread, no error."""
    import numba

    from pgpe_rl.estimators import _fused_numba

    _fused_numba._kernel()  # the serial kernel compiled before numba.njit is broken below

    def broken(*args, **kwargs):
        def decorate(fn):
            def launch(*a):
                raise RuntimeError("no threading layer")

            return launch

        return decorate

    monkeypatch.setattr(_fused_numba, "_REGION", None)
    monkeypatch.setattr(numba, "njit", broken)

    def region_state(k):
        assert _fused_numba._REGION is (None if k == 1 else False)

    _assert_same_bits(_passes_on_threads((1, 2, 2), _reuse(gen, 23 * 256 - 100, 3, dtype=torch.float32), region_state))


def test_the_backend_is_checked(gen):
    theta, returns, eta, tau, log_q = _reuse(gen, 300, 20, dtype=torch.float32)
    with pytest.raises(ValueError, match="backend must be"):
        fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, 2.0, 97, backend="fast")
    args16 = [x.to(torch.bfloat16) for x in (theta, returns, eta, tau, log_q)]
    with pytest.raises(ValueError, match="backend='numba' takes CPU float32/float64 records; got torch.bfloat16"):
        fused_iw_pgpe_ob(*args16, 2.0, 97, backend="numba")
    # "auto" takes torch ops where the compiled loop does not apply, and agrees with them
    auto = fused_iw_pgpe_ob(*args16, 2.0, 97, backend="auto")
    ref = fused_iw_pgpe_ob(*args16, 2.0, 97, backend="torch")
    assert torch.equal(auto.grad_eta, ref.grad_eta) and torch.equal(auto.grad_tau, ref.grad_tau)


def test_the_compiled_pass_chunk_sums_are_those_of_its_per_record_outputs(gen):
    """chunk_pass's per-chunk maxima and sums, rescaled as the chunk's largest log-weight rises
    (records sorted by log-weight, so it rises all along), equal the sums formed in torch from
    its per-record outputs: ŵ = exp(log w − mⱼ), u = ‖f‖² ŵ², (ŵR′, ŵ)ᵀ[z | y], the count of
    truncated weights and the sum of the untruncated log-weights (the input check)."""
    from pgpe_rl.estimators import _fused_numba

    theta, returns, eta, tau, log_q = _reuse(gen, 700, 9, (2,))
    order = log_importance_weights(theta, eta, tau, log_q).argsort(-1)
    theta = theta.gather(-2, order.unsqueeze(-1).expand_as(theta)).contiguous()
    returns, log_q = returns.gather(-1, order), log_q.gather(-1, order)
    tinv = tau.reciprocal()
    c_log = tau.log().sum(-1) + 9 * (0.5 + 0.5 * math.log(2 * math.pi))
    rc = returns - returns[:, :1]
    log_w, sq, mask = torch.empty_like(returns), torch.empty_like(returns), torch.empty(returns.shape, dtype=torch.bool)
    cmax, acc, stats = _fused_numba.chunk_pass(theta, eta, tinv, tinv.square(), c_log, log_q, returns, math.log(2.0),
                                               log_w, sq, mask, rows=96)
    untruncated = log_importance_weights(theta, eta, tau, log_q)
    torch.testing.assert_close(log_w, untruncated.clamp(max=math.log(2.0)), rtol=1e-12, atol=1e-12)
    assert torch.equal(mask, log_w == math.log(2.0)) and mask.any() and not mask.all()
    z = (theta - eta.unsqueeze(-2)) * tinv.unsqueeze(-2)
    y = z.square() - 1
    torch.testing.assert_close(sq, (y + y.square() + 1).mul(tinv.square().unsqueeze(-2)).sum(-1), rtol=1e-12, atol=0)
    for c, s0 in enumerate(range(0, 700, 96)):
        sl = slice(s0, s0 + 96)
        m = log_w[:, sl].amax(-1)
        w = (log_w[:, sl] - m.unsqueeze(-1)).exp()
        u = sq[:, sl] * w.square()
        want = torch.stack((w.sum(-1), w.square().sum(-1), (w * rc[:, sl]).sum(-1), u.sum(-1), (u * rc[:, sl]).sum(-1),
                            u.amax(-1), mask[:, sl].sum(-1).to(w.dtype), untruncated[:, sl].sum(-1)), -1)
        torch.testing.assert_close(cmax[c, :, 0], m, rtol=0, atol=0)
        torch.testing.assert_close(stats[c], want, rtol=1e-12, atol=0)
        zy = torch.cat((z[:, sl], y[:, sl]), -1)
        torch.testing.assert_close(acc[c, :, 0], ((w * rc[:, sl]).unsqueeze(-1) * zy).sum(-2), rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(acc[c, :, 1], (w.unsqueeze(-1) * zy).sum(-2), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("truncation", [None, 2.0])
def test_zero_dimensional_theta_gives_the_composition_empty_gradient(truncation):
    """d = 0 (a policy without parameters): the fused kernel, in either form, returns the empty
    gradient and the baseline of the composition (the compiled call is not made for no data)."""
    gen = torch.Generator().manual_seed(0)
    theta, eta, tau = torch.zeros(5, 0, dtype=D64), torch.zeros(0, dtype=D64), torch.ones(0, dtype=D64)
    returns, log_q = torch.randn(5, generator=gen, dtype=D64), torch.randn(5, generator=gen, dtype=D64)
    g, b = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, truncation, method="fused")
    ref, ref_b = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, truncation, method="composed")
    assert g.eta.shape == g.tau.shape == (0,)
    torch.testing.assert_close(b, ref_b, rtol=1e-12, atol=0)



# -- compiled_whole: the loss module's call -------------------------------------------------------


def _compiled_whole_cases(gen):
    yield _reuse(gen, 1000, 12, dtype=torch.float32)  # the benchmark's shape, one trial
    yield _reuse(gen, 400, 12, (3,))  # several trials, float64


@pytest.mark.parametrize("truncation", [None, 2.0])
def test_compiled_whole_is_fused_iw_pgpe_ob_in_every_field_it_returns(gen, fused_backend, truncation):
    """compiled_whole (what PGPELoss calls on the records it has read): under the compiled
    backend, the same bits as fused_iw_pgpe_ob(details=True) in the estimate, b*, the mean
    coefficient, the ESS, the surrogate's value and every diagnostic, without the log-weights
    and the mask; under the torch backend None (the caller's general path takes the torch form)."""
    from pgpe_rl.estimators._fused import compiled_whole

    for theta, returns, eta, tau, log_q in _compiled_whole_cases(gen):
        out = compiled_whole(theta, returns, eta, tau, log_q, truncation)
        if fused_backend == "torch":
            assert out is None
            continue
        ref = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, truncation, details=True)
        assert ref.diagnostics is not None  # the compiled whole-records call made it too
        assert out.log_weights is None and out.truncated is None and out.finite
        for name in ("grad_eta", "grad_tau", "baseline", "mean_coef", "ess", "value"):
            assert torch.equal(getattr(out, name), getattr(ref, name)), name
        assert set(out.diagnostics) >= {"ess", "max_log_weight", "max_weight", "frac_truncated", "grad_norm"}
        for name, x in out.diagnostics.items():
            assert torch.equal(x, ref.diagnostics[name]), name


def test_compiled_whole_declines_what_it_does_not_take(gen, fused_backend):
    """None, for the caller's general path, where records are more than one chunk, where they are
    not float32/float64 (bfloat16: the compiled call has no such form), where a record entry
    requires grad (the compiled call reads the memory as numpy arrays) and where an input is not
    finite (the general path raises the composition's error)."""
    from pgpe_rl.estimators._fused import DEFAULT_CHUNK_BYTES, compiled_whole

    theta, returns, eta, tau, log_q = _reuse(gen, DEFAULT_CHUNK_BYTES // 8 // 12 + 1, 12)  # one record past a chunk
    assert compiled_whole(theta, returns, eta, tau, log_q, 2.0) is None
    theta, returns, eta, tau, log_q = _reuse(gen, 400, 12, (2,))
    for k in range(3):
        args = [theta, returns, log_q]
        args[k] = args[k].clone().requires_grad_()
        assert compiled_whole(args[0], args[1], eta, tau, args[2], 2.0) is None
    half = [x.to(torch.bfloat16) for x in (theta, returns, eta, tau, log_q)]
    assert compiled_whole(*half, 2.0) is None
    bad = returns.clone()
    bad[1, 7] = float("nan")
    assert compiled_whole(theta, bad, eta, tau, log_q, 2.0) is None
    if fused_backend == "numba":
        assert compiled_whole(theta, returns, eta, tau, log_q, 2.0) is not None


def test_compiled_whole_takes_the_robust_coefficients_where_a_record_dominates(gen, fused_backend):
    """A stale θ with log w ≈ +40 untruncated holds nearly all of b*'s mass: compiled_whole
    returns what fused_iw_pgpe_ob returns there, the robust coefficients (its log-weights with
    them), and the estimate is the composition's."""
    from pgpe_rl.estimators._fused import compiled_whole

    theta, returns, eta, tau, log_q = _reuse(gen, 600, 12, (2,))
    log_q = log_q.clone()
    log_q[1, 3] -= 40.0
    out = compiled_whole(theta, returns, eta, tau, log_q, None)
    if fused_backend == "torch":
        assert out is None
        return
    ref = fused_iw_pgpe_ob(theta, returns, eta, tau, log_q, None, details=True)
    assert ref.diagnostics is None and out.diagnostics is None  # the robust torch form, not the compiled call's
    assert torch.equal(out.log_weights, ref.log_weights)
    for name in ("grad_eta", "grad_tau", "baseline", "mean_coef", "ess"):
        assert torch.equal(getattr(out, name), getattr(ref, name)), name
    _assert_same((RhoGradient(out.grad_eta, out.grad_tau), out.baseline),
                 iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, method="composed"))


def test_the_whole_records_call_hands_over_what_is_asked(gen):
    """_fused_numba.whole_pass: the log-weights only with ``weights`` and the truncation mask only
    with ``details``, ``weights`` and a truncation; b* alone without ``details``, the loss
    module's eight per-trial fields with it; the mask, where given, is the composition's."""
    from pgpe_rl.estimators import _fused_numba

    theta, returns, eta, tau, log_q = _reuse(gen, 300, 12, (2,))
    log_c = math.log(2.0)
    fields = {"baseline", "max_log_weight", "mean_coef", "ess", "frac_truncated", "value", "grad_norm", "max_weight"}
    _, _, _, log_w, mask, _, _, got = _fused_numba.whole_pass(theta, eta, tau, log_q, returns, log_c, True, False)
    assert log_w is None and mask is None and set(got) == fields
    _, _, _, log_w, mask, _, _, got = _fused_numba.whole_pass(theta, eta, tau, log_q, returns, log_c, False, True)
    assert mask is None and set(got) == {"baseline"}
    ref_lw, ref_mask = truncate_log_weights(log_importance_weights(theta, eta, tau, log_q), 2.0)
    torch.testing.assert_close(log_w, ref_lw, rtol=1e-12, atol=1e-12)
    _, _, _, log_w, mask, _, _, got = _fused_numba.whole_pass(theta, eta, tau, log_q, returns, log_c, True, True)
    assert 0 < ref_mask.sum() < ref_mask.numel() and torch.equal(mask, ref_mask) and set(got) == fields
    _, _, _, _, mask, _, _, _ = _fused_numba.whole_pass(theta, eta, tau, log_q, returns, None, True, True)
    assert mask is None  # nothing truncated without a truncation
