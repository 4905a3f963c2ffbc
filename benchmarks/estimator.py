"""Time of one IW-PGPE-OB gradient (Thm 4.2) against bare torch expressions of the same arithmetic.

One gradient = the log importance weights from θ and the recorded log q = log p(θ|ρ′), their
truncation at c = 2 (§4.3.3), the optimal baseline b* of Thm 4.2, and ∇η Ĵ, ∇τ Ĵ, over M stored
records of dimension d (float32, one trial). For each (M, d) this times, interleaved in the same
run:

* ``loss``: the call a user makes, ``PGPELoss(hp, baseline="optimal", weighting="importance",
  truncation=2.0)`` on a TensorDict of M records (``theta``, ``return``, ``sample_log_prob``),
  then ``backward()`` of its ``loss_pgpe`` into η and τ: reading the records, the estimate
  (the fused one-pass path from M·d ≥ 4096), the diagnostics, the autograd graph;
* ``ours``: :func:`pgpe_rl.estimators.iw_pgpe_ob_gradient` as a caller gets it (``method="auto"``:
  validation, dispatch, the fused one-pass path from M·d ≥ 4096);
* ``composed``: the same function with ``method="composed"``, the composition of
  ``log_importance_weights``, ``truncate_log_weights``, ``pgpe_optimal_baseline`` and
  ``pgpe_gradient`` (the readable reference, for scale);
* ``bare_direct``: the fastest whole-tensor expression written here: z = (θ − η)/τ and
  y = z² − 1 once, row sums by matrix-vector products, the coefficients w (R − b), two
  vector-matrix products, constants hoisted out of the call; no checks;
* ``bare_chunked``: the same arithmetic in one pass over chunks of 2¹⁷ elements (z and y stay in
  cache), accumulating Σ wR [z|y] and Σ w [z|y] per chunk and applying b at the end
  (Σ w (R − b) x = Σ w R x − b Σ w x), short rows tiled for the broadcast ops; no checks;
* ``floor``: for scale, the floor under any loss module's call: a TorchRL ``LossModule`` that
  reads the three entries and computes nothing, its loss an ``autograd.Function`` handing back a
  stored gradient, plus ``backward()`` (``floor/bare``: how much of the 1.5× budget that alone
  takes).

The ``loss`` and ``ours`` rows of the records larger than one chunk run the fused pass as the
compiled loop of :mod:`pgpe_rl.estimators._fused_numba` (CPU, float32/float64), as
``pgpe-train`` does.

It prints the times (median of ``--repeats`` interleaved rounds, each timing the mean over
≥ 50 ms of calls for the small shapes), loss / min(bare) and ours / min(bare) (the median over
the rounds of each round's ratio; the target for both is ≤ 1.5), and the effective bandwidth of the loss, bytes of θ, R and log q read once divided by its
time, beside the streaming read rate of ``x.sum()`` over a 400 MB float32 tensor measured in the
same run with the same number of threads (the target at (10⁵, 10³) is ≥ 30 % of it). It also
prints the largest relative error of the loss's −∇ρ, of ``ours`` and of the bare forms against
``composed`` (against ``bare_direct`` at the largest shape, where the composition takes seconds
and is timed once).

Every number is given twice: by wall clock and by the CPU time of the benchmark process (all its
threads). The machine this was written on is shared (2 cores, load often 5–12): wall times there
move by 2–4× with the load while CPU times, which leave out the time the threads wait for a
core, move by ~20%; the ratios are measured within one run, interleaved. ``--threads 1 2`` gives
one table per thread count.

    python benchmarks/estimator.py [--repeats 7] [--threads 1 2] [--shapes 1000x12 100000x1000]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and benchmarks/mujoco.py would
# shadow the mujoco package (which torchrl, behind the loss module, imports): drop the folder.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import torch  # noqa: E402

from pgpe_rl.estimators import hyper_log_prob, iw_pgpe_ob_gradient  # noqa: E402

TRUNCATION = 2.0
SHAPES = ((1_000, 12), (100_000, 12), (10_000, 1_000), (100_000, 1_000))
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
Grad = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def make_records(m: int, d: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """θ ~ p(·|ρ′), log q = log p(θ|ρ′), and a target ρ a little away from ρ′ (as after a few
    updates), returns a smooth function of θ plus noise."""
    gen = torch.Generator().manual_seed(seed)
    eta_p = torch.randn(d, generator=gen)
    tau_p = 0.5 + torch.rand(d, generator=gen)
    theta = eta_p + tau_p * torch.randn(m, d, generator=gen)
    log_q = hyper_log_prob(theta, eta_p, tau_p)
    eta = eta_p + 0.02 * tau_p * torch.randn(d, generator=gen)
    tau = tau_p * (1.0 - 0.01 * torch.rand(d, generator=gen))
    returns = -(theta - 0.3).square().mean(-1) + 0.1 * torch.randn(m, generator=gen)
    return theta, returns, eta, tau, log_q


_MINUS_ONE = torch.tensor(-1.0)


def bare_direct(theta, returns, eta, tau, log_q, c: float = TRUNCATION) -> Grad:
    """Whole-tensor form: two [M, d] temporaries (z, y), everything else vectors, constants hoisted."""
    m, d = theta.shape
    tinv = tau.reciprocal()
    tinv2 = tinv.square()
    z = (theta - eta).mul_(tinv)
    y = torch.addcmul(_MINUS_ONE, z, z)
    a = (tau.log().sum() + d * (0.5 + _LOG_SQRT_2PI)).neg_() - log_q
    log_w = torch.addmv(a, y, torch.full((d,), -0.5)).clamp_(max=math.log(c))
    sq_norm = torch.addcmul(y, y, y).mv(tinv2).add_(tinv2.sum())
    rc = returns - returns[0]
    b_c = torch.softmax(sq_norm.log_().add_(log_w, alpha=2.0), 0).dot(rc)
    mx = log_w.max()
    coef = (log_w - mx).exp_().mul_(rc - b_c).mul_(mx.exp() / m)
    return (coef @ z).mul_(tinv), (coef @ y).mul_(tinv), b_c + returns[0]


def bare_chunked(theta, returns, eta, tau, log_q, c: float = TRUNCATION, chunk: int = 1 << 17) -> Grad:
    """One pass over row chunks; per chunk: z, y (in cache), log w, Σ ŵR′[z|y] and Σ ŵ[z|y] with
    ŵ = exp(log w − chunk max), R′ = R − R₀; b* and the shifts applied at the end. Short rows
    (d < 256) are viewed k rows at a time against η, 1/τ tiled k times for the broadcast ops."""
    m, d = theta.shape
    k = -(-256 // d) if d < 256 else 1
    rows = max(k, min(m, chunk // d) // k * k)
    tinv = tau.reciprocal()
    eta_t, tinv_t = eta.repeat(k), tinv.repeat(k)
    tinv2 = tinv.square()
    ones = torch.ones(d)
    a = -(tau.log().sum() + d * (0.5 + _LOG_SQRT_2PI)) - log_q
    rc = returns - returns[0]
    log_w = torch.empty(m)
    sq_norm = torch.empty(m)
    sums, maxes = [], []
    zb, yb, vb = torch.empty(rows, d), torch.empty(rows, d), torch.empty(2, rows)
    for s in range(0, m, rows):
        e = min(m, s + rows)
        z, y, v = zb[: e - s], yb[: e - s], vb[:, : e - s]
        main = (e - s) // k * k
        if main:
            zt = z[:main].view(-1, k * d)
            torch.sub(theta[s : s + main].view(-1, k * d), eta_t, out=zt).mul_(tinv_t)
        if main < e - s:
            torch.sub(theta[s + main : e], eta, out=z[main:]).mul_(tinv)
        torch.addcmul(_MINUS_ONE, z, z, out=y)
        lw = torch.add(a[s:e], y @ ones, alpha=-0.5, out=log_w[s:e]).clamp_(max=math.log(c))
        mx = lw.max()
        torch.sub(lw, mx, out=v[1]).exp_()
        torch.mul(v[1], rc[s:e], out=v[0])
        sums.append(torch.cat([v @ z, v @ y], 1))
        maxes.append(mx)
        torch.mv(y.addcmul_(y, y), tinv2, out=sq_norm[s:e])
    sq_norm.add_(tinv2.sum())
    b_c = (torch.softmax(2.0 * log_w + sq_norm.log_(), 0) * rc).sum()
    mx = torch.stack(maxes)
    top = mx.max()
    tot = (torch.stack(sums) * (mx - top).exp()[:, None, None]).sum(0)
    g = (tot[0] - b_c * tot[1]) * (top.exp() / m)
    return g[:d] * tinv, g[d:] * tinv, b_c + returns[0]


def _time(fn: Callable[[], object], min_seconds: float) -> tuple[float, float]:
    """(wall, CPU) seconds per call, calling ``fn`` until ``min_seconds`` of wall time have passed
    (at least once). CPU time is the process's (``time.process_time``, all torch threads): time
    spent descheduled by other processes is not counted."""
    calls, start, cpu = 0, time.perf_counter(), time.process_time()
    while True:
        fn()
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            return elapsed / calls, (time.process_time() - cpu) / calls


def streaming_read_rate(repeats: int) -> tuple[float, float]:
    """Bytes per second of ``x.sum()`` over 10⁸ float32 (400 MB), median of ``repeats``, by wall
    and by CPU time (with the current number of torch threads; CPU time over all of them)."""
    x = torch.randn(100_000_000)
    x.sum()
    times = [_time(x.sum, 0.0) for _ in range(repeats)]
    nbytes = x.numel() * x.element_size()
    return nbytes / statistics.median(t[0] for t in times), nbytes / statistics.median(t[1] for t in times)


def _rel_err(g: Grad, ref: Grad) -> float:
    num = max(float((a - b).abs().max()) for a, b in zip(g[:2], ref[:2]))
    den = max(float(b.abs().max()) for b in ref[:2])
    return num / den


def loss_call(theta, returns, eta, tau, log_q) -> Callable[[], Grad]:
    """The loss module's call on a TensorDict of records, with backward into ρ: returns ∇ρ loss
    as ``backward()`` left it in ``.grad`` (minus the estimate: :func:`_negated` for the error)
    and the logged baseline. What is timed is what a training step does, the call and
    ``backward()``, nothing after."""
    from tensordict import TensorDict

    from pgpe_rl.distributions import GaussianHyperPolicy
    from pgpe_rl.objectives import PGPELoss

    hp = GaussianHyperPolicy(eta, tau)
    loss = PGPELoss(hp, baseline="optimal", weighting="importance", truncation=TRUNCATION)
    records = TensorDict({"theta": theta, "return": returns, "sample_log_prob": log_q}, batch_size=[theta.shape[0]])

    def call() -> Grad:
        hp.eta.grad = hp.tau.grad = None
        out = loss(records)
        out["loss_pgpe"].backward()
        return hp.eta.grad, hp.tau.grad, out["baseline"]

    return call


def _negated(fn: Callable[[], Grad]) -> Callable[[], Grad]:
    """``fn`` with its two gradients negated (the loss's ∇ρ loss as the estimate −∇ρ loss)."""

    def call() -> Grad:
        g_eta, g_tau, b = fn()
        return -g_eta, -g_tau, b

    return call


def floor_call(theta, returns, eta, tau, log_q) -> Callable[[], None]:
    """The floor under any loss module's call, for scale: a TorchRL ``LossModule`` that reads the
    three record entries and does no arithmetic, its loss an ``autograd.Function`` whose backward
    hands back a stored gradient, returned in a one-entry TensorDict, then ``backward()``."""
    from tensordict import TensorDict
    from tensordict.nn import dispatch
    from torchrl.objectives import LossModule

    class _Stored(torch.autograd.Function):
        @staticmethod
        def forward(ctx, e, t, g_eta, g_tau):
            ctx.g = (g_eta, g_tau)
            return e.new_zeros(())

        @staticmethod
        def backward(ctx, grad_output):
            return -grad_output * ctx.g[0], -grad_output * ctx.g[1], None, None

    class _Empty(LossModule):
        in_keys = ["theta", "return", "sample_log_prob"]
        out_keys = ["loss_pgpe"]

        def __init__(self):
            super().__init__()
            self.eta, self.tau = torch.nn.Parameter(eta.clone()), torch.nn.Parameter(tau.clone())
            self.g = (torch.zeros_like(eta), torch.zeros_like(tau))

        @dispatch
        def forward(self, tensordict):
            for key in self.in_keys:
                tensordict.get(key)
            return TensorDict({"loss_pgpe": _Stored.apply(self.eta, self.tau, *self.g)}, batch_size=[])

    module = _Empty()
    records = TensorDict({"theta": theta, "return": returns, "sample_log_prob": log_q}, batch_size=[theta.shape[0]])

    def call() -> None:
        module.eta.grad = module.tau.grad = None
        module(records)["loss_pgpe"].backward()

    return call


def bench(m: int, d: int, repeats: int, time_composed: bool) -> dict[str, object]:
    """Median (wall, CPU) seconds of each variant; relative error of each against ``composed``
    (against ``bare_direct`` where the composition is only timed once, outside this function)."""
    theta, returns, eta, tau, log_q = make_records(m, d)

    def ours() -> Grad:
        g, b = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, truncation=TRUNCATION)
        return g.eta, g.tau, b

    def composed() -> Grad:
        g, b = iw_pgpe_ob_gradient(theta, returns, eta, tau, log_q, truncation=TRUNCATION, method="composed")
        return g.eta, g.tau, b

    variants: dict[str, Callable[[], Grad]] = {
        "loss": loss_call(theta, returns, eta, tau, log_q),
        "ours": ours,
        "bare_direct": lambda: bare_direct(theta, returns, eta, tau, log_q),
        "bare_chunked": lambda: bare_chunked(theta, returns, eta, tau, log_q),
    }
    if time_composed:
        variants["composed"] = composed
    ref = composed() if time_composed else variants["bare_direct"]()
    errors = {name: _rel_err((_negated(fn) if name == "loss" else fn)(), ref) for name, fn in variants.items()}  # also the warm-up
    variants["floor"] = floor_call(theta, returns, eta, tau, log_q)  # computes nothing: no error
    variants["floor"]()
    min_seconds = 0.05 if m * d < 10**6 else 0.0
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in variants}
    for rep in range(repeats):
        names = list(variants)
        names = names[rep % len(names) :] + names[: rep % len(names)]  # rotate the order
        for name in names:
            times[name].append(_time(variants[name], min_seconds))
    med = {name: (statistics.median(t[0] for t in ts), statistics.median(t[1] for t in ts)) for name, ts in times.items()}
    # the ratios as medians over the rounds of each round's ratio (paired: a burst of load on the
    # shared machine slows every variant of a round alike)
    bare = [tuple(min(a[k], b[k]) for k in (0, 1)) for a, b in zip(times["bare_direct"], times["bare_chunked"])]
    ratios = {
        name: tuple(statistics.median(t[k] / b[k] for t, b in zip(times[name], bare)) for k in (0, 1))
        for name in ("loss", "ours", "floor")
    }
    nbytes = (theta.numel() + returns.numel() + log_q.numel()) * theta.element_size()
    return {"times": med, "ratios": ratios, "errors": errors, "bytes": nbytes}


def table(threads: int, args) -> None:
    torch.set_num_threads(threads)
    stream = streaming_read_rate(args.repeats)
    print(
        f"\ntorch {torch.__version__}, {torch.get_num_threads()} thread(s), float32, truncation c = {TRUNCATION}, "
        f"median of {args.repeats} interleaved timings"
    )
    print(f"streaming read rate (x.sum() over 400 MB): wall {stream[0] / 1e9:.2f} GB/s, CPU {stream[1] / 1e9:.2f} GB/s")
    print("floor/bare: a loss module that reads the records and computes nothing, with backward (floor_call)")
    rows = []
    for shape in args.shapes:
        m, d = (int(x) for x in shape.lower().split("x"))
        big = m * d >= args.time_composed_below
        r = bench(m, d, args.repeats, time_composed=not big)
        if big:  # one call of the composition, for scale
            records = make_records(m, d)
            wall, cpu = time.perf_counter(), time.process_time()
            iw_pgpe_ob_gradient(*records, truncation=TRUNCATION, method="composed")
            r["times"]["composed"] = (time.perf_counter() - wall, time.process_time() - cpu)
            del records
        rows.append((m, d, r))
    for k, clock in enumerate(("wall-clock", f"CPU time of the benchmark process ({threads} thread(s))")):
        print(f"\n{clock}")
        print(
            f"{'M':>8}{'d':>6}{'loss ms':>10}{'ours ms':>10}{'direct ms':>11}{'chunked ms':>12}{'composed ms':>13}"
            f"{'loss/bare':>11}{'ours/bare':>11}{'floor/bare':>12}{'GB/s':>7}{'% stream':>10}"
            + (f"{'max rel err':>13}" if k == 0 else "")
        )
        for m, d, r in rows:
            t = {name: v[k] for name, v in r["times"].items()}
            bw = r["bytes"] / t["loss"]
            err = max(v for name, v in r["errors"].items() if name != "composed")
            print(
                f"{m:>8}{d:>6}{t['loss'] * 1e3:>10.3f}{t['ours'] * 1e3:>10.3f}{t['bare_direct'] * 1e3:>11.3f}"
                f"{t['bare_chunked'] * 1e3:>12.3f}{t['composed'] * 1e3:>13.1f}{r['ratios']['loss'][k]:>11.2f}"
                f"{r['ratios']['ours'][k]:>11.2f}{r['ratios']['floor'][k]:>12.2f}{bw / 1e9:>7.2f}{100 * bw / stream[k]:>9.1f}%"
                + (f"{err:>13.1e}" if k == 0 else "")
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="one table per thread count")
    parser.add_argument("--shapes", nargs="+", default=[f"{m}x{d}" for m, d in SHAPES], help="MxD ...")
    parser.add_argument(
        "--time-composed-below", type=float, default=2e7,
        help="M·d from which the composition (seconds per call there) is timed once only",
    )
    args = parser.parse_args()
    for threads in args.threads:
        table(threads, args)


if __name__ == "__main__":
    main()
