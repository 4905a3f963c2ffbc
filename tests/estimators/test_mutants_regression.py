"""Tests written for mutants of the regression estimators (eNAC, RWR) and the centered ranks that
survived the mutation run (docs/testing.md, "Mutation testing"). Each checks a property no other
test pinned down: a closed form computed here from the estimator's definition, an error's type and
the field its message names, a shape on inputs with several trial dims, or the dtype of the result
under a non-default default dtype. The mutants each one kills are named in its docstring (mutmut's
names, in the module pgpe_rl.estimators.<module>)."""

from __future__ import annotations

import pytest
import torch

from pgpe_rl.estimators import centered_ranks, enac_regression, rwr_update

D64 = torch.float64


@pytest.fixture
def default_float64():
    """torch's default dtype set to float64 for one test (restored after it)."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        yield
    finally:
        torch.set_default_dtype(old)


# -- eNAC: the weighted, ridge-regularised least squares of Rₙ on [ψₙ, 1] ---------------------------


def _enac_closed_form(psi: torch.Tensor, r: torch.Tensor, w: torch.Tensor, ridge: float) -> tuple[torch.Tensor, torch.Tensor]:
    """argmin over (g, J) of Σₙ wₙ (Rₙ − ψₙᵀg − J)² + λ' ‖g‖², λ' = ridge · tr C / p with
    C = Σ sₙ (ψₙ − ψ̄)(ψₙ − ψ̄)ᵀ, s = w/Σw: the uncentred joint normal equations of one trial
    (psi [N, p], r [N], w [N]), not the centred form the library solves."""
    n, p = psi.shape
    s = w / w.sum()
    psi_bar = s @ psi
    tr_c = sum(float(s[i]) * float((psi[i] - psi_bar).square().sum()) for i in range(n))
    lam = ridge * tr_c / p
    x = torch.cat([psi, torch.ones(n, 1, dtype=psi.dtype)], 1)  # [N, p + 1]
    a = x.T @ (s[:, None] * x)
    a[:p, :p] += lam * torch.eye(p, dtype=psi.dtype)  # only g is penalised
    sol = torch.linalg.solve(a, x.T @ (s * r))
    return sol[:p], sol[p]


def test_enac_large_ridge_is_relative_to_each_trials_own_scale(gen):
    """nac.x_enac_regression__mutmut_87 (tr C summed over every trial, not per trial) and _102
    (`live` only where tr C / p > 1): at ridge 0.5 each trial's ridge is 0.5 · tr Cᵢ / p, checked
    against the closed form for two trials whose scores differ in scale by 300 (tr C / p ≈ 9 and
    ≈ 1e-4)."""
    n, p = 7, 3
    psi = torch.randn(2, n, p, generator=gen, dtype=D64) * torch.tensor([3.0, 0.01], dtype=D64)[:, None, None]
    r = torch.randn(2, n, generator=gen, dtype=D64)
    w = 0.2 + torch.rand(2, n, generator=gen, dtype=D64)
    g, j = enac_regression(psi, r, w.log(), ridge=0.5)
    for b in range(2):
        g_want, j_want = _enac_closed_form(psi[b], r[b], w[b], 0.5)
        assert g_want.abs().max() > 0.01  # the closed form is not the zero that an inactive trial gives
        torch.testing.assert_close(g[b], g_want, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(j[b], j_want, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("batch", [(), (2, 3)])
def test_enac_without_weights_and_other_trial_dims(gen, batch):
    """nac.x__normalized_weights__mutmut_8 (the uniform weights 1/shape[+1] instead of
    1/shape[−1] = 1/N): with no trial dims (shape [N]) and with two ([2, 3, N]) every record has
    weight 1/N. Against the closed form, default ridge."""
    n, p = 6, 2
    psi = torch.randn(*batch, n, p, generator=gen, dtype=D64)
    r = torch.randn(*batch, n, generator=gen, dtype=D64)
    g, j = enac_regression(psi, r)
    assert g.shape == (*batch, p) and j.shape == batch
    flat_psi, flat_r = psi.reshape(-1, n, p), r.reshape(-1, n)
    flat_g, flat_j = g.reshape(-1, p), j.reshape(-1)
    for b in range(flat_psi.shape[0]):
        g_want, j_want = _enac_closed_form(flat_psi[b], flat_r[b], torch.ones(n, dtype=D64), 1e-6)
        torch.testing.assert_close(flat_g[b], g_want, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(flat_j[b], j_want, rtol=1e-10, atol=1e-12)


def test_enac_excluded_first_record_with_a_far_return_changes_nothing(gen):
    """nac.x_enac_regression__mutmut_68 (dr = r + r̄ instead of r − r̄). The two agree in exact
    arithmetic (Σ sₙ(ψₙ − ψ̄) = 0) but not in floating point once r̄ is large: here the first
    record, on which the returns are centred, has weight 0 and return −1e15, so r̄ = 1e15. The
    returns of the other four are small integers (exact at 1e15) and their weights 1/4, so the
    original is exact: the same as leaving the record out. The mutant adds 2e15 · Σ s dψ, the
    rounding of a zero (g moves by ~0.07)."""
    psi = torch.randn(5, 2, generator=gen, dtype=D64)
    r = torch.tensor([-1e15, 1.0, -2.0, 3.0, 0.0], dtype=D64)
    log_w = torch.tensor([-torch.inf, 0.0, 0.0, 0.0, 0.0], dtype=D64)
    g, j = enac_regression(psi, r, log_w)
    g_want, j_want = _enac_closed_form(psi[1:], r[1:], torch.ones(4, dtype=D64), 1e-6)
    torch.testing.assert_close(g, g_want, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(j, j_want, rtol=1e-12, atol=1e-12)


def test_enac_singular_system_without_ridge_takes_the_pseudo_inverse(gen):
    """nac.x_enac_regression__mutmut_132 (the pseudo-inverse never taken when Cholesky fails),
    _135–_139 (its result or arguments broken), _142–_146 (the right side's unsqueeze or the
    result's squeeze at the wrong dim). A score coordinate that is 0 in every record makes C
    singular (a zero first row and column, so Cholesky fails at the first pivot) and with
    ridge = 0 the solve must fall back to the pseudo-inverse: the minimum-norm solution, g = 0 on
    that coordinate and the regression on the others. Trial dims [2, 1] (a size-1 dim that a
    squeeze of every size-1 dim would remove), p = 3."""
    n, p = 6, 3
    psi = torch.randn(2, 1, n, p, generator=gen, dtype=D64)
    psi[..., 0] = 0.0
    r = torch.randn(2, 1, n, generator=gen, dtype=D64)
    w = 0.2 + torch.rand(2, 1, n, generator=gen, dtype=D64)
    g, j = enac_regression(psi, r, w.log(), ridge=0.0)
    assert g.shape == (2, 1, p) and j.shape == (2, 1)
    for b in range(2):
        g_want, j_want = _enac_closed_form(psi[b, 0, :, 1:], r[b, 0], w[b, 0], 0.0)
        torch.testing.assert_close(g[b, 0], torch.cat([torch.zeros(1, dtype=D64), g_want]), rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(j[b, 0], j_want, rtol=1e-10, atol=1e-12)


def test_enac_keeps_float32_under_a_float64_default_dtype(gen, default_float64):
    """nac.x_enac_regression__mutmut_114, _117 (the identity built in the default dtype): the
    result has the inputs' dtype whatever torch's default, and equals the float64 result to
    float32 precision."""
    psi = torch.randn(3, 8, 2, generator=gen, dtype=D64)
    r = torch.randn(3, 8, generator=gen, dtype=D64)
    g64, j64 = enac_regression(psi, r, ridge=0.1)
    g32, j32 = enac_regression(psi.float(), r.float(), ridge=0.1)
    assert g32.dtype == torch.float32 and j32.dtype == torch.float32
    torch.testing.assert_close(g32, g64.float(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(j32, j64.float(), rtol=1e-4, atol=1e-5)


def test_enac_error_messages_name_the_field(gen):
    """nac.x_enac_regression__mutmut_1 (the shape check `or` → `and`), _7–_9 (its message),
    _15–_18 (the N = 0 message), _23/_27/_28 and _29/_33/_34 (check_finite told another name)."""
    psi = torch.randn(4, 3, generator=gen, dtype=D64)
    r = torch.randn(4, generator=gen, dtype=D64)
    with pytest.raises(ValueError, match=r"^scores must have shape \[\*B, N, p\] and returns \[\*B, N\]; got \(4, 3\) and \(5,\)$"):
        enac_regression(psi, torch.zeros(5, dtype=D64))
    with pytest.raises(ValueError, match=r"^no records \(N = 0\)$"):
        enac_regression(psi[:0], r[:0])
    bad = psi.clone()
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"^scores contains a non-finite value nan at index \(1, 2\)"):
        enac_regression(bad, r)
    bad = r.clone()
    bad[2] = float("inf")
    with pytest.raises(ValueError, match=r"^returns contains a non-finite value inf at index \(2,\)"):
        enac_regression(psi, bad)


# -- RWR: M̂ = (Σ u φφᵀ + λ'I)⁻¹ Σ u φ aᵀ -------------------------------------------------------------


def _rwr_closed_form(a: torch.Tensor, f: torch.Tensor, u: torch.Tensor, ridge: float) -> tuple[torch.Tensor, torch.Tensor]:
    """M̂ = (Σₙ uₙ Σₜ φφᵀ + λ'I)⁻¹ Σₙ uₙ Σₜ φ aᵀ, λ' = ridge · tr(Σₙ sₙ Σₜ φφᵀ)/ℓ with s = u/Σu,
    and σ̂ⱼ² = Σₙ uₙ Σₜ (aₜⱼ − M̂ⱼᵀφ)² / (T Σ u), summed record by record for one trial
    (a [N, T, k], f [N, T, ℓ], u [N])."""
    n, t, ell = f.shape
    s = u / u.sum()
    gram = torch.zeros(ell, ell, dtype=f.dtype)
    cross = torch.zeros(ell, a.shape[-1], dtype=f.dtype)
    for i in range(n):
        for step in range(t):
            gram += s[i] * torch.outer(f[i, step], f[i, step])
            cross += s[i] * torch.outer(f[i, step], a[i, step])
    lam = ridge * float(torch.trace(gram)) / ell
    mu = torch.linalg.solve(gram + lam * torch.eye(ell, dtype=f.dtype), cross)
    var = sum(s[i] * (a[i] - f[i] @ mu).square().sum(0) for i in range(n)) / t
    return mu, var.sqrt()


def test_rwr_large_ridge_against_the_closed_form(gen):
    """rwr.x_rwr_update__mutmut_81 (λ' = ridge / scale), _103 (gram − λ'I) and _79 (`live` only
    where tr A / ℓ > 1): at ridge 0.5, for two trials whose features differ in scale by 30
    (tr A / ℓ ≈ 9 and ≈ 0.01)."""
    n, t, ell, k = 5, 3, 3, 2
    f = torch.randn(2, n, t, ell, generator=gen, dtype=D64) * torch.tensor([3.0, 0.1], dtype=D64)[:, None, None, None]
    a = torch.randn(2, n, t, k, generator=gen, dtype=D64)
    u = 0.2 + torch.rand(2, n, generator=gen, dtype=D64)
    mu, sigma = rwr_update(a, f, u.log(), ridge=0.5)
    for b in range(2):
        mu_want, sigma_want = _rwr_closed_form(a[b], f[b], u[b], 0.5)
        torch.testing.assert_close(mu[b], mu_want, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(sigma[b], sigma_want, rtol=1e-10, atol=1e-12)


def test_rwr_singular_system_without_ridge_takes_the_pseudo_inverse(gen):
    """rwr.x_rwr_update__mutmut_108 (the pseudo-inverse never taken), _109 (taken only where some
    Cholesky succeeded), _110 (info ≠ 1: a failure at the first pivot ignored), _111–_114 (its
    result or arguments broken). The first feature is 0 in every step of every trial, so the
    system's first pivot is 0 and every trial's Cholesky fails at it (info = 1); with ridge = 0
    the update is the minimum-norm least squares: row 0 of M̂ is 0, the rest the regression on the
    other features."""
    n, t, ell, k = 5, 3, 3, 2
    f = torch.randn(2, n, t, ell, generator=gen, dtype=D64)
    f[..., 0] = 0.0
    a = torch.randn(2, n, t, k, generator=gen, dtype=D64)
    u = 0.2 + torch.rand(2, n, generator=gen, dtype=D64)
    mu, sigma = rwr_update(a, f, u.log(), ridge=0.0)
    assert mu.shape == (2, ell, k) and sigma.shape == (2, k)
    for b in range(2):
        mu_want, sigma_want = _rwr_closed_form(a[b], f[b, ..., 1:], u[b], 0.0)
        torch.testing.assert_close(mu[b], torch.cat([torch.zeros(1, k, dtype=D64), mu_want]), rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(sigma[b], sigma_want, rtol=1e-10, atol=1e-12)


def test_rwr_keeps_float32_under_a_float64_default_dtype(gen, default_float64):
    """rwr.x_rwr_update__mutmut_91, _94 (the identity built in the default dtype): the result has
    the inputs' dtype whatever torch's default, and equals the float64 result to float32
    precision."""
    f = torch.randn(2, 5, 3, 3, generator=gen, dtype=D64)
    a = torch.randn(2, 5, 3, 2, generator=gen, dtype=D64)
    u = 0.2 + torch.rand(2, 5, generator=gen, dtype=D64)
    mu64, sigma64 = rwr_update(a, f, u.log(), ridge=0.1)
    mu32, sigma32 = rwr_update(a.float(), f.float(), u.log().float(), ridge=0.1)
    assert mu32.dtype == torch.float32 and sigma32.dtype == torch.float32
    torch.testing.assert_close(mu32, mu64.float(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(sigma32, sigma64.float(), rtol=1e-4, atol=1e-5)


def test_rwr_negative_ridge_is_named(gen):
    """rwr.x_rwr_update__mutmut_25 (the message dropped)."""
    f = torch.randn(4, 3, 2, generator=gen, dtype=D64)
    a = torch.randn(4, 3, 1, generator=gen, dtype=D64)
    with pytest.raises(ValueError, match=r"^ridge must be ≥ 0; got -0\.5$"):
        rwr_update(a, f, ridge=-0.5)


# -- centered ranks -------------------------------------------------------------------------------------


def _ranks_by_counting(r: torch.Tensor) -> torch.Tensor:
    """(#smaller + (#equal − 1)/2)/(N − 1) − ½ for each entry of a 1-D tensor, in float64."""
    n = r.numel()
    less = (r[:, None] > r[None, :]).sum(1).to(D64)
    equal = (r[:, None] == r[None, :]).sum(1).to(D64)
    return (less + 0.5 * (equal - 1)) / (n - 1) - 0.5


@pytest.mark.parametrize("n", [9, 2100])  # the pairwise path and the sort path (N > 2048)
def test_centered_ranks_with_two_trial_dims(gen, n):
    """shaping.x_centered_ranks__mutmut_29 (the pairwise `equal` summed over dim 1), _41 (sorted
    along dim 1) and _72 (scattered back along dim 1): with trial dims [2, 3] dim 1 is a trial
    dim, not the records. Each trial's ranks by counting, ties included."""
    r = torch.randint(0, 40, (2, 3, n), generator=gen).to(D64)
    u = centered_ranks(r)
    assert u.shape == (2, 3, n)
    for i in range(2):
        for j in range(3):
            torch.testing.assert_close(u[i, j], _ranks_by_counting(r[i, j]), rtol=0, atol=1e-15)


@pytest.mark.parametrize("n", [9, 2100])
def test_centered_ranks_keep_float32_under_a_float64_default_dtype(gen, default_float64, n):
    """shaping.x_centered_ranks__mutmut_37 (the pairwise tie count left int64, so `− 1.0` makes it
    the default dtype) and _55 (the same for the sort path's last positions): the utilities have
    the returns' dtype whatever torch's default."""
    r = torch.randint(0, 40, (2, n), generator=gen).to(torch.float32)
    u = centered_ranks(r)
    assert u.dtype == torch.float32
    for i in range(2):
        torch.testing.assert_close(u[i], _ranks_by_counting(r[i]).float(), rtol=0, atol=1e-6)
