"""The passes of :mod:`pgpe_rl.estimators._fused` as compiled loops (numba), for CPU tensors.

Two kernels: :func:`chunk_pass`, the one pass over records larger than a chunk (below), and
:func:`whole_pass`, records that fit in cache, as one call that also computes b*, the gradient
and the loss module's diagnostics (at that size the ~40 torch ops of ``_fused._whole`` cost
more than the arithmetic; θ is read twice, the second time from cache, for the coefficients
wₙ (Rₙ − b*) formed directly). Division follows numpy's IEEE semantics (``error_model="numpy"``:
1/0 = inf, never an exception), as torch does.

The torch form of the pass (``_fused._chunked``) runs ~8 torch ops per chunk of records, each a
pass over the chunk in cache; at (N, d) = (10⁵, 10³) that is compute- and cache-bound at ~2 GB/s
per thread. This loop reads each θ row once from memory and does all of it while the row is in
L1: z = (θ − η)/τ, y = z² − 1, the row sums Σ y and Σ (y + y²)/τ², the log-weight and its
truncation, and then, four rows at a time, the per-chunk sums (ŵ R′, ŵ)ᵀ [z | y] of the module
docstring of ``_fused`` (ŵ = exp(log w − m), m the largest log-weight of the chunk so far: the
sums are rescaled when it rises, so that each chunk's sums leave the loop scaled by its own
largest log-weight, as the torch pass's do).

The outputs are those of the torch pass (log w, the truncation mask, ‖f‖², the chunk maxima and
the chunk sums) and, per chunk, the sums behind b*, its largest softmax weight, the ESS and the
mean coefficient (:func:`chunk_pass`); ``_fused._chunked`` combines the chunks, checks the inputs
and takes the dominant-record fallback in torch, as before. Chunks are independent, so splitting them over threads gives the
same numbers for any thread count: two threads take one range from its two ends, each one
serial, GIL-free call, and meet where their speeds put them (:func:`_pass`). Floating-point semantics are IEEE except that
sums may be reassociated (``fastmath={"reassoc", "contract"}``: vectorised reductions and fused
multiply-adds), so NaN and ±inf propagate as in torch, which the caller's input check relies on.
No reassociated sum sits in a loop that also stores: LLVM vectorises such a loop behind a runtime
check that the stored array lies apart from the ones read, and where the check fails (malloc put the
scratch row just after an input row) the scalar loop sums in another order, which made the bits
depend on where memory lay (``tests/estimators/test_fused_numba.py`` reads the IR for it).
"""

from __future__ import annotations

import importlib.util
import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

__all__ = ["available", "chunk_pass", "whole_pass", "CHUNK_ROWS", "WHOLE_FIELDS"]

# Rows per chunk: each chunk writes 4 d-vectors of sums, 4/CHUNK_ROWS of the bytes it reads.
CHUNK_ROWS = 256

_FLAGS = {"reassoc", "contract"}
_HAVE_NUMBA = importlib.util.find_spec("numba") is not None
_KERNELS: dict = {}


def _kernel(fn=None):
    """``fn`` (``_pass`` by default) compiled (numba is imported on first use: ~0.4 s that no
    other path pays; the machine code is cached on disk next to this file, or in numba's user
    cache)."""
    fn = _pass if fn is None else fn
    k = _KERNELS.get(fn.__name__)
    if k is None:
        k = _KERNELS[fn.__name__] = compile_kernel(fn)
    return k


def compile_kernel(fn, cache: bool = True):
    """``fn`` as numba compiles every kernel here (GIL-free, ``_FLAGS``, numpy's division);
    ``cache=False`` keeps its LLVM IR inspectable (tests/estimators/test_fused_numba.py)."""
    import numba

    return numba.njit(nogil=True, cache=cache, fastmath=_FLAGS, error_model="numpy")(fn)


def _pass(th, eta, tinv, tinv2, tsum, c_log, log_q, ret, log_c, clip, rows, q0, q1, back, claimed, log_w, sq, trunc,
          cmax, acc, stats):
    """Chunks q0..q1 of the flat (trial, chunk) index (the loop :func:`chunk_pass` describes),
    from the last down with ``back``. With ``claimed`` (one flag per chunk; empty: none) each
    chunk is flagged before it is done, and the loop stops at the first chunk flagged already:
    two threads from the two ends of the same range meet wherever their speeds put them (a
    chunk both reach at once is done twice, to the same bits: its sums are formed in scratch
    and copied out)."""
    nb, n, d = th.shape
    n_chunks = cmax.shape[0]
    one = th.dtype.type(1.0)
    half = th.dtype.type(0.5)
    zb = np.empty((4, d), th.dtype)
    w = np.zeros(4, th.dtype)
    wr = np.zeros(4, th.dtype)
    acc_c = np.empty((2, 2 * d), th.dtype)
    shared = claimed.size > 0
    for step in range(q1 - q0):
        q = q1 - 1 - step if back else q0 + step
        if shared:
            if claimed[q]:
                break
            claimed[q] = 1
        t = q // n_chunks
        c = q - t * n_chunks
        s0 = c * rows
        s1 = min(n, s0 + rows)
        m = -np.inf
        acc_c[:, :] = 0.0
        # Σ ŵ, Σ ŵ², Σ ŵ R′, Σ u, Σ u R′, max u with u = ‖f‖² ŵ² (b*'s softmax weights, unnormalised)
        s_w = s_w2 = s_wr = s_u = s_ur = u_max = th.dtype.type(0.0)
        chk = th.dtype.type(0.0)  # Σ of the untruncated log-weights: the input check
        n_tr = 0
        neg_c = -c_log[t]
        r0 = ret[t, 0]
        i = s0
        while i < s1:
            nr = min(4, s1 - i)
            mb = -np.inf
            for r in range(nr):
                s_y = th.dtype.type(0.0)
                s_q = th.dtype.type(0.0)
                # z first, its sums in a loop of its own that stores nothing: a loop that stores
                # and reduces is vectorised behind a runtime check that the stored row lies apart
                # from the rows it reads, and where malloc put zb just after one of them, the
                # check sent the sums to the scalar loop, another order: other bits, by address
                # (tests/estimators/test_fused_numba.py)
                for j in range(d):
                    zb[r, j] = (th[t, i + r, j] - eta[t, j]) * tinv[t, j]
                for j in range(d):
                    z = zb[r, j]
                    y = z * z - one
                    s_y += y
                    s_q += (y + y * y) * tinv2[t, j]
                lw = (neg_c - log_q[t, i + r]) - half * s_y  # log w = a − ½ Σ y, a = −c_log − log q
                chk += lw
                if clip:
                    trunc[t, i + r] = lw > log_c
                    if lw > log_c:
                        lw = log_c
                        n_tr += 1
                log_w[t, i + r] = lw
                sq[t, i + r] = s_q + tsum[t]
                if lw > mb:
                    mb = lw
            if mb > m:  # the chunk's largest log-weight rose: rescale its sums to the new one
                if m > -np.inf:
                    f = math.exp(m - mb)
                    for k in range(2):
                        for j in range(2 * d):
                            acc_c[k, j] *= f
                    f2 = f * f
                    s_w *= f
                    s_wr *= f
                    s_w2 *= f2
                    s_u *= f2
                    s_ur *= f2
                    u_max *= f2
                m = mb
            for r in range(4):
                if r < nr and m > -np.inf:
                    w[r] = math.exp(log_w[t, i + r] - m)
                    wr[r] = w[r] * (ret[t, i + r] - r0)
                else:
                    w[r] = 0.0
                    wr[r] = 0.0
            for r in range(nr):
                u = sq[t, i + r] * w[r] * w[r]
                s_w += w[r]
                s_w2 += w[r] * w[r]
                s_wr += wr[r]
                s_u += u
                s_ur += u * (ret[t, i + r] - r0)
                if u > u_max:
                    u_max = u
            for r in range(nr, 4):
                for j in range(d):
                    zb[r, j] = 0.0
            w0, w1, w2, w3 = w[0], w[1], w[2], w[3]
            v0, v1, v2, v3 = wr[0], wr[1], wr[2], wr[3]
            for j in range(d):
                z0, z1, z2, z3 = zb[0, j], zb[1, j], zb[2, j], zb[3, j]
                y0, y1, y2, y3 = z0 * z0 - one, z1 * z1 - one, z2 * z2 - one, z3 * z3 - one
                acc_c[0, j] += v0 * z0 + v1 * z1 + v2 * z2 + v3 * z3
                acc_c[0, d + j] += v0 * y0 + v1 * y1 + v2 * y2 + v3 * y3
                acc_c[1, j] += w0 * z0 + w1 * z1 + w2 * z2 + w3 * z3
                acc_c[1, d + j] += w0 * y0 + w1 * y1 + w2 * y2 + w3 * y3
            i += nr
        acc[c, t] = acc_c
        cmax[c, t, 0] = m
        st = stats[c, t]
        st[0], st[1], st[2], st[3], st[4], st[5], st[6], st[7] = s_w, s_w2, s_wr, s_u, s_ur, u_max, n_tr, chk


# The per-trial scalars of :func:`whole_pass`, in this order.
WHOLE_FIELDS = ("baseline", "max_log_weight", "top_share", "check", "mean_coef", "ess", "frac_truncated", "value",
                "grad_norm", "max_weight")


def _whole(th, eta, tau, log_q, ret, log_c, clip, mask, out, trunc):
    """Every trial of records that fit in cache, in two passes over θ (the second for the
    coefficients wₙ (Rₙ − b*), formed directly once b* is known), as :func:`whole_pass` says.
    ``out`` [nb, n + 2d + len(WHOLE_FIELDS)]: log w, then (∇η Ĵ | ∇τ Ĵ), then the fields.
    Returns (Σ of the checks, the largest m, the largest share) over the trials."""
    nb, n, d = th.shape
    dt = th.dtype.type
    one = dt(1.0)
    half = dt(0.5)
    sq = np.empty(n, th.dtype)
    wb = np.empty(n, th.dtype)
    tinv = np.empty(d, th.dtype)
    tinv2 = np.empty(d, th.dtype)
    const = dt(d * (0.5 + 0.5 * math.log(2.0 * math.pi)))
    chk_all = dt(0.0)
    m_all = dt(-np.inf)
    top_all = dt(0.0)
    for t in range(nb):
        log_tau = dt(0.0)
        tsum = dt(0.0)
        for j in range(d):
            tinv[j] = one / tau[t, j]
            tinv2[j] = tinv[j] * tinv[j]
            tsum += tinv2[j]
            log_tau += np.log(tau[t, j])
        c_log = log_tau + const  # Σ log τ + d (½ + ½ log 2π): NaN or −inf where some τ ≤ 0
        ot = out[t]
        # pass 1: log w (truncated), ‖f‖² = Σ (y + y² + 1)/τ², the check (untruncated log w)
        m = dt(-np.inf)
        chk = dt(0.0)
        n_tr = 0
        for i in range(n):
            s_y = dt(0.0)
            s_q = dt(0.0)
            for j in range(d):
                z = (th[t, i, j] - eta[t, j]) * tinv[j]
                y = z * z - one
                s_y += y
                s_q += (y + y * y) * tinv2[j]
            lw = -c_log - log_q[t, i] - half * s_y
            chk += lw
            if clip:
                tr = lw > log_c
                if mask:
                    trunc[t, i] = tr
                if tr:
                    lw = log_c
                    n_tr += 1
            ot[i] = lw
            sq[i] = s_q + tsum
            if lw > m:
                m = lw
        # b* (Thm 4.2) around R₀: Σ u R′ / Σ u with u = ‖f‖² ŵ², ŵ = exp(log w − m); the ESS
        r0 = ret[t, 0]
        s_w = s_w2 = s_wr = s_u = s_ur = u_max = dt(0.0)
        for i in range(n):
            w = math.exp(ot[i] - m)
            wb[i] = w
            rc = ret[t, i] - r0
            u = sq[i] * w * w
            s_w += w
            s_w2 += w * w
            s_wr += w * rc
            s_u += u
            s_ur += u * rc
            if u > u_max:
                u_max = u
        bc = s_ur / s_u
        chk += bc
        # pass 2: Σ ŵ (R′ − b′) [z | y], then × exp(m)/N and 1/τ
        for j in range(n, n + 2 * d):
            ot[j] = 0.0
        for i in range(n):
            c = wb[i] * (ret[t, i] - r0 - bc)
            for j in range(d):
                z = (th[t, i, j] - eta[t, j]) * tinv[j]
                ot[n + j] += c * z
                ot[n + d + j] += c * (z * z - one)
        e_m = math.exp(m)
        scale = e_m / n
        tg = dt(0.0)
        g2 = dt(0.0)
        for j in range(n, n + d):
            ot[j + d] *= scale
            tg += ot[j + d]  # Σ τ Ĝτ
            ot[j] *= scale * tinv[j - n]
            ot[j + d] *= tinv[j - n]
            g2 += ot[j] * ot[j] + ot[j + d] * ot[j + d]
        mean_coef = (s_wr - bc * s_w) * scale
        k = n + 2 * d
        top = u_max / s_u
        ot[k] = bc + r0
        ot[k + 1] = m
        ot[k + 2] = top
        ot[k + 3] = chk
        ot[k + 4] = mean_coef
        ot[k + 5] = s_w * s_w / s_w2
        ot[k + 6] = n_tr / n
        ot[k + 7] = -(tg + 2.0 * mean_coef * c_log)  # the surrogate's value at ρ (PGPELoss)
        ot[k + 8] = math.sqrt(g2)
        ot[k + 9] = e_m
        chk_all += chk
        m_all = max(m_all, m)
        top_all = max(top_all, top)
    return chk_all, m_all, top_all


def whole_pass(th, eta, tau, log_q, returns, log_c, details: bool = False, weights: bool = True):
    """IW-PGPE-OB (Thm 4.2) on records ``th`` [*B, n, d] small enough to stay in cache, in one
    compiled call (reshaped on the numpy side: at this size each torch op costs more than the
    arithmetic). ``eta``, ``tau`` [*B, d] (or numpy arrays [∏B, d]); ``log_q``, ``returns``
    [*B, n]; all C-contiguous CPU tensors of th's dtype. Truncation at ``log_c`` unless it is
    None.

    Returns ``(ok, m, top, log_w [*B, n] (None without ``weights``), truncated [*B, n] (bool,
    with ``details``, ``weights`` and ``log_c``; else None), g_eta [*B, d], g_tau [*B, d],
    fields)``: ``ok`` whether every input is finite (the check of ``_fused``'s module
    docstring), ``m`` and ``top`` the largest log-weight and the largest softmax weight of b*
    over the trials (the gradient is exact only where m ≤ ¼ of the dtype's log-range and top ≤ ½;
    elsewhere the caller takes the robust coefficients), and ``fields`` a dict of [*B] tensors
    named by ``WHOLE_FIELDS`` but for top and the check (the numbers above), b* alone without
    ``details``: b*, m, 1/N Σ wₙ (Rₙ − b*), Kish's ESS, the fraction of truncated weights,
    −Σ τ Ĝτ − 2 c̄ (Σ log τ + d log √(2πe)) (the surrogate's value,
    :class:`pgpe_rl.objectives.pgpe.EstimatorSurrogate`), ‖∇ρ Ĵ‖ and exp(m)."""
    shape = th.shape
    batch, n, d = shape[:-2], shape[-2], shape[-1]
    th_np = th.numpy()
    nb = th_np.size // (n * d)
    dt = th_np.dtype
    k = n + 2 * d
    out = np.empty((nb, k + len(WHOLE_FIELDS)), dt)
    clip = log_c is not None
    mask = details and weights and clip
    trunc = np.empty((nb, n), np.bool_) if mask else _NO_MASK
    if isinstance(eta, torch.Tensor):
        eta, tau = eta.numpy().reshape(nb, d), tau.numpy().reshape(nb, d)
    chk, m, top = _kernel(_whole)(
        th_np.reshape(nb, n, d), eta, tau, log_q.numpy().reshape(nb, n),
        returns.numpy().reshape(nb, n), dt.type(log_c if clip else 0.0), clip, mask, out, trunc)
    # each tensor handed over costs ~1 µs, about what the kernel spends on 60 records: only those asked for
    out = out.reshape(*batch, -1)
    tensor = torch.from_numpy
    fields = {name: tensor(out[..., k + i]) for i, name in (_FIELDS_TAKEN if details else _FIELDS_TAKEN[:1])}
    return (math.isfinite(chk), float(m), float(top), tensor(out[..., :n]) if weights else None,
            tensor(trunc.reshape(*batch, n)) if mask else None, tensor(out[..., n : n + d]), tensor(out[..., n + d : k]), fields)


# the fields handed over as tensors, b* first (the check and the largest share are returned as numbers)
_FIELDS_TAKEN = tuple((i, name) for i, name in enumerate(WHOLE_FIELDS) if name not in ("check", "top_share"))
_NO_MASK = np.empty((0, 0), np.bool_)  # never written (no mask wanted)


def available(theta: torch.Tensor) -> bool:
    """Whether the compiled pass takes these records: numba installed, CPU, float32 or float64."""
    return _HAVE_NUMBA and theta.is_cpu and theta.dtype in (torch.float32, torch.float64)


_POOL: ThreadPoolExecutor | None = None


def _pool(workers: int) -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None or _POOL._max_workers != workers:
        if _POOL is not None:
            _POOL.shutdown(wait=False)
        _POOL = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="pgpe_rl_fused")
    return _POOL


def _reset_pool_after_fork() -> None:
    global _POOL, _REGION
    _POOL = None
    _REGION = False  # GNU OpenMP's threads do not survive a fork (_parallel_region)


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_reset_pool_after_fork)


def chunk_pass(th, eta, tinv, tinv2, c_log, log_q, returns, log_c, log_w, sq_norm, truncated, rows: int = CHUNK_ROWS):
    """The pass over ``th`` [nb, n, d] (C-contiguous): fills ``log_w`` (truncated at ``log_c``
    unless it is None), ``sq_norm`` [nb, n] (‖f‖² = Σ (y + y² + 1)/τ²) and ``truncated`` [nb, n]
    (the mask; None: not wanted), and returns ``(chunk_max [n_chunks, nb, 1], acc [n_chunks, nb,
    2, 2d], stats [n_chunks, nb, 8])``: ``chunk_max`` and ``acc`` as ``_fused._chunked`` uses them,
    and per chunk, with ŵ = exp(log w − chunk_max), R′ = R − R₀ and u = ‖f‖² ŵ², the sums Σ ŵ,
    Σ ŵ², Σ ŵ R′, Σ u, Σ u R′, max u (the ESS, the mean coefficient and b* = R₀ + Σ u R′ / Σ u
    with its largest softmax weight, without another pass over the records), the number of
    truncated weights, and the sum of the untruncated log-weights (finite iff every input is, as
    ``_fused``'s module docstring says). log w = a − ½ Σ y with a = −``c_log`` − log q, formed in
    the loop as the torch pass forms it. ``eta``, ``tinv``, ``tinv2`` are [nb, d], ``c_log``
    (Σ log τ + d (½ + ½ log 2π)) [nb], ``log_q``, ``returns`` [nb, n]. Runs on
    ``torch.get_num_threads()`` threads."""
    nb, n, d = th.shape
    dt = th.dtype
    n_chunks = -(-n // rows)
    chunk_max = torch.empty(n_chunks, nb, 1, dtype=dt)
    acc = torch.empty(n_chunks, nb, 2, 2 * d, dtype=dt)
    stats = torch.empty(n_chunks, nb, 8, dtype=dt)
    clip = log_c is not None
    trunc = truncated if truncated is not None else torch.empty(nb, n, dtype=torch.bool)
    tinv2 = tinv2.contiguous()
    args = [x.numpy() for x in (th, eta.contiguous(), tinv.contiguous(), tinv2, tinv2.sum(-1), c_log.contiguous(),
                                log_q.contiguous(), returns.contiguous())]
    np_dt = args[0].dtype
    c = np_dt.type(log_c if clip else 0.0)
    outs = [x.numpy() for x in (log_w, sq_norm, trunc, chunk_max, acc, stats)]
    total = nb * n_chunks
    workers = max(1, min(torch.get_num_threads(), total))
    kernel = _kernel()
    if workers == 1:
        kernel(*args, c, clip, rows, 0, total, False, _NO_CLAIMS, *outs)
    elif not _parallel_region(workers, (*args, c, clip, rows, total), outs):
        # ⌈workers/2⌉ ranges of the chunks, each done by two threads from its two ends (one thread
        # for the last range of an odd count), each thread one GIL-free call
        claimed = np.zeros(total, np.uint8)
        ranges = -(-workers // 2)
        bounds = [total * k // ranges for k in range(ranges + 1)]
        jobs = [(lo, hi, back) for lo, hi in zip(bounds, bounds[1:]) for back in (False, True)][:workers]
        pool = _pool(workers - 1)
        futures = [pool.submit(kernel, *args, c, clip, rows, lo, hi, back, claimed, *outs) for lo, hi, back in jobs[1:]]
        lo, hi, back = jobs[0]
        kernel(*args, c, clip, rows, lo, hi, back, claimed, *outs)
        for f in futures:
            f.result()
    return chunk_max, acc, stats


_NO_CLAIMS = np.empty(0, np.uint8)  # one thread: nothing to claim


def _shares(th, eta, tinv, tinv2, tsum, c_log, log_q, ret, log_c, clip, rows, total, workers, claimed, log_w, sq, trunc,
            cmax, acc, stats):
    """The threads of :func:`chunk_pass` as one parallel region of numba's threading layer: thread
    k takes range k // 2 of ⌈workers/2⌉ from its front (k even) or its back (k odd), as the
    thread pool's jobs do."""
    ranges = (workers + 1) // 2
    for k in _prange(workers):
        r = k // 2
        _pass_kernel(th, eta, tinv, tinv2, tsum, c_log, log_q, ret, log_c, clip, rows, total * r // ranges,
                     total * (r + 1) // ranges, k % 2 == 1, claimed, log_w, sq, trunc, cmax, acc, stats)


_prange = range  # numba.prange and the compiled _pass, once numba is imported (_parallel_region)
_pass_kernel = None
_REGION = None  # the compiled _shares; False: not used (_parallel_region)


def _parallel_region(workers: int, args: tuple, outs: list) -> bool:
    """Run :func:`chunk_pass`'s threads as one parallel region of numba's threading layer
    (OpenMP or TBB) rather than this module's thread pool; False where it is not used: numba's
    layer is ``workqueue`` (it takes no launches from two threads at once), or this process is a
    fork of one that may have started OpenMP threads (GNU OpenMP is not fork-safe).

    Why not the pool: its threads sleep between passes, and on a machine whose other cores are
    busy or idle-halted (the 2-core VM this was measured on: torch's OpenMP workers spin for a
    while after any torch op large enough to run in parallel) a woken helper starts late or
    shares a core: at (10⁵, 12) on 2 threads the pass took 2.9–3.4 ms right after a parallel
    torch op, its one-thread time, against 1.5–1.8 ms as an OpenMP region. The region's threads
    are told not to spin after it (``OMP_WAIT_POLICY=PASSIVE``, read once as numba's OpenMP
    library loads), so that they leave the cores to torch's."""
    global _REGION, _prange, _pass_kernel
    if _REGION is False:
        return False
    import numba

    first = _REGION is None
    if first:
        saved = os.environ.get("OMP_WAIT_POLICY")
        _prange, _pass_kernel = numba.prange, _kernel()
        _REGION = numba.njit(parallel=True, nogil=True, cache=True)(_shares)
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    previous = numba.get_num_threads()
    workers = min(workers, numba.config.NUMBA_NUM_THREADS)
    try:
        numba.set_num_threads(workers)
        _REGION(*args, workers, np.zeros(args[-1], np.uint8), *outs)
    except Exception:
        if not first:
            raise
        _REGION = False  # no parallel region here (it failed to compile or to launch): the pool
        return False
    finally:
        numba.set_num_threads(previous)
        if first:
            if saved is None:
                os.environ.pop("OMP_WAIT_POLICY", None)
            else:
                os.environ["OMP_WAIT_POLICY"] = saved
    if numba.threading_layer() == "workqueue":
        _REGION = False  # this launch was one at a time; later ones take the pool
    return True
