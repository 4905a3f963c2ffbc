"""GaussianReinforceLoss: −∇ loss equals the REINFORCE estimators (Eq. 2.2, §3.3.1, §4.3.2)."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict

from pgpe_rl.distributions import LinearGaussianPolicyParams
from pgpe_rl.estimators import (
    effective_sample_size,
    moving_average_baseline,
    policy_log_prob,
    reinforce_gradient,
    reinforce_optimal_baseline,
    self_normalize_log_weights,
    trajectory_log_weights,
    truncate_log_weights,
)
from pgpe_rl.estimators.reinforce import trajectory_statistics
from pgpe_rl.objectives import GaussianReinforceLoss

D64 = torch.float64
B, N, T, ELL, K, ITERS = (2,), 4, 5, 3, 2, 2


def _policy(gen):
    return LinearGaussianPolicyParams(torch.randn(*B, ELL, K, generator=gen, dtype=D64), 0.5 + torch.rand(*B, K, generator=gen, dtype=D64))


def _records(gen, pol):
    mu, sigma = pol.mu.detach(), pol.sigma.detach()
    parts = []
    for it in range(ITERS):
        m = mu if it == ITERS - 1 else mu + 0.2 * torch.randn(mu.shape, generator=gen, dtype=D64)
        s = sigma if it == ITERS - 1 else sigma * 1.2
        f = torch.randn(*B, N, T, ELL, generator=gen, dtype=D64)
        a = f @ m.unsqueeze(-3) + s[:, None, None, :] * torch.randn(*B, N, T, K, generator=gen, dtype=D64)
        parts.append(
            TensorDict(
                {
                    "features": f,
                    "action": a,
                    "return": -a.square().sum((-1, -2)),
                    "sample_log_prob": policy_log_prob(a, f, m, s).sum(-1),
                    "iteration": torch.full((*B, N), it),
                },
                batch_size=[*B, N],
            )
        )
    return torch.cat(parts, -1)


def _with_statistics(td):
    """The records with the trajectory statistics gaussian_batch adds."""
    stats = trajectory_statistics(td["action"], td["features"])
    out = td.clone()
    out.update({"features_gram": stats.gram, "features_action": stats.features_action, "action_sq": stats.action_sq})
    return out


COMBOS = [
    c
    for c in itertools.product(["none", "moving", "optimal"], ["none", "naive", "importance"], [None, 2.0], [False, True], [False, True])
    if not (c[0] == "moving" and c[1] != "none")
    and not ((c[2] is not None or c[3]) and c[1] != "importance")
    and not (c[4] and c[0] != "optimal")
]


@pytest.mark.parametrize("stats", [False, True], ids=["trajectories", "statistics"])
@pytest.mark.parametrize("baseline,weighting,truncation,self_normalize,loo", COMBOS)
def test_minus_gradient_of_loss_is_the_estimator(gen, baseline, weighting, truncation, self_normalize, loo, stats):
    """−∇ loss is the trajectory-form estimator, whether the loss reads the steps or the records'
    statistics."""
    pol = _policy(gen)
    td = _records(gen, pol)
    if stats:
        td = _with_statistics(td)
    out = GaussianReinforceLoss(pol, baseline=baseline, weighting=weighting, truncation=truncation, self_normalize=self_normalize, leave_one_out=loo)(td)
    out["loss_reinforce"].backward()
    mu, sigma = pol.mu.detach(), pol.sigma.detach()
    sel = td[..., td["iteration"][0] == ITERS - 1] if weighting == "none" else td
    a, f, r = sel["action"], sel["features"], sel["return"]
    lw = None
    if weighting == "importance":
        lw, _ = truncate_log_weights(trajectory_log_weights(a, f, mu, sigma, sel["sample_log_prob"]), truncation)
        if self_normalize:
            lw = self_normalize_log_weights(lw)
    b = {"none": lambda: 0.0, "moving": lambda: moving_average_baseline(r, None, 0.1)[0],
         "optimal": lambda: reinforce_optimal_baseline(a, f, mu, sigma, r, lw, loo)}[baseline]()
    g = reinforce_gradient(a, f, mu, sigma, r, b, lw)
    torch.testing.assert_close(-pol.mu.grad, g.mu, rtol=0, atol=1e-10)
    torch.testing.assert_close(-pol.sigma.grad, g.sigma, rtol=0, atol=1e-10)
    torch.testing.assert_close(out["grad_norm"], g.norm(), rtol=0, atol=1e-10)
    if lw is not None:
        torch.testing.assert_close(out["ess"], effective_sample_size(lw), rtol=0, atol=1e-10)


def test_on_policy_importance_weights_are_exactly_one(gen):
    pol = _policy(gen)
    td = _records(gen, pol)
    td = td[..., td["iteration"][0] == ITERS - 1]
    out = GaussianReinforceLoss(pol, weighting="importance")(td)
    assert torch.equal(out["max_log_weight"], torch.zeros(B, dtype=D64))


def test_errors(gen):
    pol = _policy(gen)
    td = _records(gen, pol)
    with pytest.raises(ValueError, match="on-policy"):
        GaussianReinforceLoss(pol, baseline="moving", weighting="naive")
    bad = td.clone()
    bad["action"] = torch.zeros(*bad.batch_size, T, K + 1, dtype=D64)
    with pytest.raises(ValueError, match=r"'action' \(action\) must have shape \[2, 8, 5, 2\]"):
        GaussianReinforceLoss(pol, weighting="naive")(bad)
    td["return"][0, 1] = float("inf")
    with pytest.raises(ValueError, match=r"returns contains a non-finite value inf at index \(0, 1\)"):
        GaussianReinforceLoss(pol, weighting="naive")(td)


# -- the statistics path (records with features_gram, features_action, action_sq) -------------------


def _both_paths(gen, policy=None, **options):
    """One loss, the same records with and without the statistics: (outputs, (∇M, ∇σ)) each."""
    pol = _policy(gen) if policy is None else policy
    td = _records(gen, pol)
    outs, grads = [], []
    for records in (td, _with_statistics(td)):
        pol.mu.grad = pol.sigma.grad = None
        out = GaussianReinforceLoss(pol, **options)(records)
        out["loss_reinforce"].backward()
        outs.append(out)
        grads.append((pol.mu.grad.clone(), pol.sigma.grad.clone()))
    return outs, grads


def _rel(x, y):
    x, y = x.detach(), y.detach()
    return float((x - y).abs().max() / y.abs().max().clamp_min(1e-300))


@pytest.mark.parametrize("baseline,weighting,truncation,self_normalize,loo", COMBOS)
def test_statistics_path_equals_trajectory_path(gen, baseline, weighting, truncation, self_normalize, loo):
    """The loss, its gradient, the baseline and the log-weight diagnostics agree to 1e-12 relative
    (float64; off-policy records of two iterations, with and without truncation)."""
    (traj, stat), ((gm_t, gs_t), (gm_s, gs_s)) = _both_paths(
        gen, baseline=baseline, weighting=weighting, truncation=truncation, self_normalize=self_normalize, leave_one_out=loo
    )
    assert _rel(stat["loss_reinforce"], traj["loss_reinforce"]) < 1e-12
    assert _rel(gm_s, gm_t) < 1e-12 and _rel(gs_s, gs_t) < 1e-12
    for key in ("baseline", "grad_norm", "ess", "max_weight"):
        assert _rel(stat[key], traj[key]) < 1e-12, key
    assert float((stat["max_log_weight"] - traj["max_log_weight"]).abs().max()) < 1e-12
    assert torch.equal(stat["frac_truncated"], traj["frac_truncated"])
    assert stat["n_records"] == traj["n_records"]


def test_importance_log_weights_of_both_paths_agree_and_some_are_truncated(gen, monkeypatch):
    """The per-record log-weights the loss uses (before truncation), seen through a spy on the
    post-processing, agree to 1e-12; the truncation level c = 2 cuts some of them, so the
    comparison above covers truncated weights."""
    import pgpe_rl.objectives.reinforce as module

    seen = []
    real = module.GaussianReinforceLoss._post_process

    def spy(self, log_w):
        seen.append(log_w.clone())
        return real(self, log_w)

    monkeypatch.setattr(module.GaussianReinforceLoss, "_post_process", spy)
    (traj, stat), _ = _both_paths(gen, weighting="importance", truncation=2.0)
    assert len(seen) == 2 and float((seen[1] - seen[0]).abs().max()) < 1e-12
    assert float(traj["frac_truncated"].min()) > 0


def test_statistics_path_reads_no_steps(gen, monkeypatch):
    """With the statistics present, none of the O(T·ℓ·k) trajectory functions runs; without them,
    the statistics form does not run."""
    import pgpe_rl.objectives.reinforce as module

    pol = _policy(gen)
    td = _records(gen, pol)

    def boom(*args, **kwargs):
        raise AssertionError("a trajectory-form function ran")

    with monkeypatch.context() as m:
        for name in ("trajectory_log_weights", "trajectory_scores", "reinforce_optimal_baseline", "policy_log_prob"):
            m.setattr(module, name, boom)
        GaussianReinforceLoss(pol, weighting="importance", truncation=2.0)(_with_statistics(td))["loss_reinforce"].backward()
    with monkeypatch.context() as m:
        m.setattr(module, "statistics_terms", boom)
        GaussianReinforceLoss(pol, weighting="importance", truncation=2.0)(td)["loss_reinforce"].backward()


def test_statistics_path_with_a_float32_policy_computes_in_float64(gen):
    """A float32 policy on float64 records: the statistics path works in float64 and returns the
    policy's dtype; it agrees with the float64 policy's loss to float32 rounding."""
    pol = _policy(gen)
    td = _with_statistics(_records(gen, pol))
    pol32 = LinearGaussianPolicyParams(pol.mu.detach().float(), pol.sigma.detach().float())
    out32 = GaussianReinforceLoss(pol32, weighting="importance")(td)
    out64 = GaussianReinforceLoss(pol, weighting="importance")(td)
    out32["loss_reinforce"].backward()
    out64["loss_reinforce"].backward()
    assert pol32.mu.grad.dtype == torch.float32 and out32["baseline"].dtype == torch.float32
    assert _rel(pol32.mu.grad.double(), pol.mu.grad) < 1e-5


def test_partial_statistics_are_an_error(gen):
    pol = _policy(gen)
    td = _with_statistics(_records(gen, pol)).exclude("action_sq")
    with pytest.raises(KeyError, match=r"records hold the trajectory statistics \['features_gram', 'features_action'\] but not \['action_sq'\]"):
        GaussianReinforceLoss(pol, weighting="naive")(td)
    bad = _with_statistics(_records(gen, pol))
    bad["features_gram"] = torch.zeros(*bad.batch_size, ELL, ELL + 1, dtype=D64)
    with pytest.raises(ValueError, match=r"'features_gram' \(features_gram\) must have shape \[2, 8, 3, 3\]"):
        GaussianReinforceLoss(pol, weighting="naive")(bad)


def test_statistics_path_checks_returns_and_behaviour_log_likelihood(gen):
    pol = _policy(gen)
    td = _with_statistics(_records(gen, pol))
    bad = td.clone()
    bad["return"][0, 1] = float("inf")
    with pytest.raises(ValueError, match=r"returns contains a non-finite value inf at index \(0, 1\)"):
        GaussianReinforceLoss(pol, baseline="none", weighting="naive")(bad)
    bad = td.clone()
    bad["sample_log_prob"][1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"sample_log_prob contains a non-finite value nan at index \(1, 2\)"):
        GaussianReinforceLoss(pol, weighting="importance")(bad)


def _fault(kind: str, pol: LinearGaussianPolicyParams, td: TensorDict) -> str:
    """Inject one bad input into the newest iteration's records or the policy; return the
    message the error must give."""
    j = int((td["iteration"][0] == ITERS - 1).nonzero()[1])
    if kind == "nan_return":
        td["return"][1, j] = float("nan")
        return r"returns contains a non-finite value nan at index \(1, \d+\)"
    if kind == "inf_action":
        td["action"][0, j, 1, 0] = float("inf")
        if "action_sq" in td.keys():  # the statistics of those steps, as gaussian_batch writes them
            td["action_sq"][0, j, 0] = float("inf")
            return r"action_sq contains a non-finite value inf"
        return r"action contains a non-finite value inf"
    with torch.no_grad():
        if kind == "sigma_not_positive":
            pol.sigma[1, 0] = -0.5
            return r"sigma must be > 0"
        pol.mu[0, 1, 1] = float("nan")
        return r"mu contains a non-finite value nan at index \(0, 1, 1\)"


@pytest.mark.parametrize("fault", ["nan_return", "inf_action", "sigma_not_positive", "nan_mu"])
@pytest.mark.parametrize("stats", [False, True], ids=["trajectories", "statistics"])
@pytest.mark.parametrize("baseline,weighting,truncation,self_normalize,loo", COMBOS)
def test_bad_input_is_refused_on_every_option_combination(gen, fault, stats, baseline, weighting, truncation,
                                                          self_normalize, loo):
    """RELIABILITY.md, as for PGPELoss: a ValueError naming the input, before any state changes
    (no gradient, the moving average as it was). Before session 41 a NaN return on the
    trajectory form with ``baseline="none"`` or ``"moving"`` gave a NaN loss and poisoned the
    moving state."""
    pol = _policy(gen)
    td = _records(gen, pol)
    if stats:
        td = _with_statistics(td)
    loss = GaussianReinforceLoss(pol, baseline=baseline, weighting=weighting, truncation=truncation,
                                 self_normalize=self_normalize, leave_one_out=loo)
    loss(td)
    state = loss.moving_baseline.clone()
    match = _fault(fault, pol, td)
    with pytest.raises(ValueError, match=match):
        loss(td)["loss_reinforce"].backward()
    assert pol.mu.grad is None and pol.sigma.grad is None
    assert torch.equal(loss.moving_baseline, state) or (state.isnan().all() and loss.moving_baseline.isnan().all())


@pytest.mark.parametrize("cls", ["GaussianReinforceLoss", "EpisodicNACLoss"])
@pytest.mark.parametrize("weighting", ["none", "naive", "importance"])
def test_the_records_of_in_keys_give_the_loss_of_the_whole_records(gen, cls, weighting):
    """As for PGPELoss: ``records.select(*loss.in_keys)`` keeps ``iteration`` where weighting="none"
    reads it (before session 41 it did not, and the loss used every iteration's records)."""
    import pgpe_rl.objectives as objectives

    pol = _policy(gen)
    td = _records(gen, pol)
    loss = getattr(objectives, cls)(pol, weighting=weighting)
    whole, selected = loss(td), loss(td.select(*loss.in_keys))
    for key in ("n_records", "grad_norm", "baseline"):
        assert torch.equal(whole[key], selected[key]), key
    assert int(whole["n_records"]) == (N if weighting == "none" else ITERS * N)


@pytest.mark.parametrize("stats", [False, True], ids=["trajectories", "statistics"])
def test_two_stale_trajectories_beyond_the_float_range_give_signed_infinity_not_nan(gen, stats):
    """IW-REINFORCE-OB with two stale trajectories at log w = 800 and 799 (beyond float64's e^709;
    the module docstring of pgpe_rl.estimators.reinforce measures |log w| up to 1.6·10⁴ off-policy).
    b* lies between their returns, so their coefficients are +inf and −inf; the estimate is
    e^800 · ĝ with ĝ the library's own estimate at log w − 800 (b* does not change under a
    common shift of log w), i.e. ±inf with the sign of ĝ, and the loss is −Σ of it: no NaN in the
    estimator, the loss or its gradient. Before session 43 both formed +inf − inf = NaN."""
    pol = _policy(gen)
    td = _records(gen, pol)
    mu, sigma = pol.mu.detach(), pol.sigma.detach()
    a, f, r = td["action"], td["features"], td["return"]
    log_p = policy_log_prob(a, f, mu, sigma).sum(-1)
    td["sample_log_prob"] = log_p - torch.tensor([800.0, 799.0] + [0.0] * (td.shape[-1] - 2), dtype=D64)
    if stats:
        td = _with_statistics(td)
    lw = trajectory_log_weights(a, f, mu, sigma, td["sample_log_prob"])
    b = reinforce_optimal_baseline(a, f, mu, sigma, r, lw)
    torch.testing.assert_close(b, reinforce_optimal_baseline(a, f, mu, sigma, r, lw - 800.0), rtol=1e-12, atol=0)
    scaled = reinforce_gradient(a, f, mu, sigma, r, b, lw - 800.0)
    assert (scaled.mu != 0).all() and (scaled.sigma != 0).all()
    g = reinforce_gradient(a, f, mu, sigma, r, b, lw)
    assert torch.equal(g.mu, scaled.mu.sign() * torch.inf) and torch.equal(g.sigma, scaled.sigma.sign() * torch.inf)
    out = GaussianReinforceLoss(pol, baseline="optimal", weighting="importance")(td)
    out["loss_reinforce"].backward()
    assert not out["loss_reinforce"].isnan() and out["loss_reinforce"].isinf()
    assert torch.equal(-pol.mu.grad, g.mu) and torch.equal(-pol.sigma.grad, g.sigma)
    assert torch.equal(out["grad_norm"], torch.full(B, torch.inf, dtype=D64))
