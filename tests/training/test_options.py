"""The options of the loop (pgpe_rl.trainers.options), each on its own against a stand-in for the
run, then in training: τ bounds, re-weighted steps, plateau growth, restarts (with their
checkpointed state, and checkpoints of the layout before the options were pieces)."""

from __future__ import annotations

import glob
import math
import os

import pytest
import torch
from tensordict import TensorDict

from pgpe_rl._seeding import derived_generator
from pgpe_rl.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from pgpe_rl.config import ConfigError, ties_are_progress, validate
from pgpe_rl.distributions import GaussianHyperPolicy, LinearGaussianPolicyParams
from pgpe_rl.trainers import PlateauGrowth, Restarts, ReweightedSteps, TauBounds, iteration_options
from pgpe_rl.train import _Run, train

from ._util import REPO, compose_cfg

D64 = torch.float64


class _Stand:
    """The part of a run an option sees (pgpe_rl.trainers.Stepper): ρ, and loss → step calls
    recorded, with the ESS each gradient reports given in advance."""

    def __init__(self, params, ess=()):
        self.params, self.ess, self.calls = params, list(ess), []

    def gradient(self, window):
        self.calls.append("gradient")
        return {"ess": torch.tensor(self.ess.pop(0), dtype=D64), "n_records": torch.tensor(10)}

    def step(self, active=None):
        self.calls.append(("step", None if active is None else active.tolist()))
        return torch.ones(self.params.eta.shape[0], dtype=torch.int64)


def _records(returns, it):
    r = torch.tensor(returns, dtype=D64)
    return TensorDict({"return": r, "iteration": torch.full(r.shape, it, dtype=torch.int64)}, batch_size=r.shape)


# ---------------------------------------------------------------------------- TauBounds
def test_tau_bounds_floor_and_bound_on_the_iteration():
    hp = GaussianHyperPolicy(torch.zeros(2, 3, dtype=D64), torch.tensor([[1.0, 1.0, 0.1], [1.0, 1.0, 1.0]], dtype=D64), tau_floor=0.05)
    bounds = TauBounds(max_change=0.2)
    bounds.begin(hp)
    with torch.no_grad():
        hp.tau.copy_(torch.tensor([[2.0, 0.5, 0.01], [1.1, 1.0, 0.9]], dtype=D64))
    clamped = bounds.clamp(hp)
    # |Δτ/τ| ≤ 0.2 from the τ at begin(), then the floor (0.1 · 0.8 = 0.08 is above it)
    torch.testing.assert_close(hp.tau.detach(), torch.tensor([[1.2, 0.8, 0.08], [1.1, 1.0, 0.9]], dtype=D64), rtol=1e-15, atol=0)
    assert clamped.tolist() == [0, 0]
    with torch.no_grad():  # a second step of the same iteration is bounded from the same start
        hp.tau.copy_(torch.tensor([[3.0, 0.2, 0.08], [1.1, 1.0, 0.9]], dtype=D64))
    bounds.clamp(hp)
    torch.testing.assert_close(hp.tau.detach()[0], torch.tensor([1.2, 0.8, 0.08], dtype=D64), rtol=1e-15, atol=0)


def test_tau_bounds_without_max_change_is_the_floor_alone():
    hp = GaussianHyperPolicy(torch.zeros(2, 2, dtype=D64), 1.0, tau_floor=0.05)
    bounds = TauBounds()
    bounds.begin(hp)
    assert bounds.start is None  # nothing to remember
    with torch.no_grad():
        hp.tau.copy_(torch.tensor([[3.0, -1.0], [0.01, 0.5]], dtype=D64))
    assert bounds.clamp(hp).tolist() == [1, 1]
    assert torch.equal(hp.tau.detach(), torch.tensor([[3.0, 0.05], [0.05, 0.5]], dtype=D64))


def test_tau_bounds_of_the_gaussian_policy_is_its_sigma_floor():
    pol = LinearGaussianPolicyParams(torch.zeros(2, 3, 1, dtype=D64), 1.0, sigma_floor=0.05)
    bounds = TauBounds(max_change=0.2)  # validate refuses the bound for REINFORCE; σ gets its floor
    bounds.begin(pol)
    with torch.no_grad():
        pol.sigma.copy_(torch.tensor([[-0.3], [4.0]], dtype=D64))
    assert bounds.clamp(pol).tolist() == [1, 0]
    assert torch.equal(pol.sigma.detach(), torch.tensor([[0.05], [4.0]], dtype=D64))


def test_tau_bounds_refuses_a_bound_that_is_not_positive():
    with pytest.raises(ValueError, match="max_change"):
        TauBounds(0.0)


# ---------------------------------------------------------------------------- ReweightedSteps
def test_reweighted_steps_take_k_minus_one_more_steps_and_sum_the_clamps():
    run = _Stand(GaussianHyperPolicy(torch.zeros(2, 1, dtype=D64)), ess=[[10.0, 10.0]] * 3)
    out = ReweightedSteps(4).after_step(run, None, "window", {"clamped": torch.tensor([2, 0])})
    assert run.calls == ["gradient", ("step", None)] * 3  # every trial steps: no mask
    assert out["clamped"].tolist() == [5, 3]


def test_reweighted_steps_stop_each_trial_below_min_ess_and_all_when_none_is_left():
    # n_records = 10: min_ess 0.5 needs ESS ≥ 5
    run = _Stand(GaussianHyperPolicy(torch.zeros(2, 1, dtype=D64)), ess=[[9.0, 5.0], [9.0, 4.9], [4.0, 2.0], [9.0, 9.0]])
    out = ReweightedSteps(5, min_ess=0.5).after_step(run, None, "window", {"clamped": torch.tensor([0, 0])})
    assert run.calls == ["gradient", ("step", None), "gradient", ("step", [True, False]), "gradient"]
    assert out["clamped"].tolist() == [2, 2]


def test_reweighted_steps_refuse_one_step_or_a_bad_min_ess():
    with pytest.raises(ValueError, match="steps"):
        ReweightedSteps(1)
    with pytest.raises(ValueError, match="min_ess"):
        ReweightedSteps(2, min_ess=0.0)


# ---------------------------------------------------------------------------- PlateauGrowth
def test_plateau_growth_widens_only_the_trials_whose_returns_are_all_equal():
    hp = GaussianHyperPolicy(torch.zeros(2, 2, dtype=D64), torch.tensor([[1.0, 3.0], [1.0, 3.0]], dtype=D64))
    run = _Stand(hp)
    window = _records([[-17.43] * 4, [-17.43, -9.0, -17.43, -17.43]], 0)
    out = PlateauGrowth(2.0, tau_max=4.0).after_step(run, None, window, {})
    assert out["plateau"].tolist() == [True, False]
    assert torch.equal(hp.tau.detach(), torch.tensor([[2.0, 4.0], [1.0, 3.0]], dtype=D64))  # capped at 4; trial 1 untouched


def test_plateau_growth_of_an_on_policy_method_judges_this_iterations_records():
    hp = GaussianHyperPolicy(torch.zeros(1, 1, dtype=D64), 1.0)
    window = _records([[-1.0, -2.0, -1.0, -1.0]], 0)  # older records differ ...
    records = _records([[-1.0, -1.0]], 1)  # ... this iteration's do not
    assert not PlateauGrowth(2.0, 8.0).after_step(_Stand(hp), records, window, {})["plateau"].any()
    assert PlateauGrowth(2.0, 8.0, on_policy=True).after_step(_Stand(hp), records, window, {})["plateau"].all()
    assert hp.tau.item() == 2.0


def test_plateau_growth_leaves_a_trial_on_a_return_cap_it_climbed_to():
    """Trial 0's window was below the cap once; when every return is the cap it is not widened.
    Trial 1's equal returns are the lowest it has sampled: widened, as before. The low is state."""
    hp = GaussianHyperPolicy(torch.zeros(2, 1, dtype=D64), 0.5)
    grow = PlateauGrowth(2.0, tau_max=8.0)
    first = grow.after_step(_Stand(hp), None, _records([[25.0, 1000.0], [-17.43, -17.43]], 0), {})
    capped = grow.after_step(_Stand(hp), None, _records([[1000.0, 1000.0], [-17.43, -17.43]], 1), {})
    assert first["plateau"].tolist() == [False, True] and capped["plateau"].tolist() == [False, True]
    assert hp.tau.detach()[:, 0].tolist() == [0.5, 2.0]
    other = PlateauGrowth(2.0, tau_max=8.0)
    other.load_state_dict(grow.state_dict())
    assert other.low.tolist() == [25.0, -17.43]
    fresh = PlateauGrowth(2.0, tau_max=8.0)
    fresh.load_state_dict({})  # a checkpoint from before the low was kept
    assert fresh.low is None and fresh.state_dict() == {}


def test_restarts_with_ties_as_progress_leave_a_search_on_a_return_cap_and_restart_one_on_its_floor():
    """Patience 2, ``ties_are_progress``. Trial 0 climbs to the cap 1000 and samples it again every
    iteration: no restart. Trial 1 samples its floor, every return equal, from the start: restarts
    at iteration 2 (two iterations after its first), and its fresh search's low starts again (−12,
    not −17.43). By default (ties are no progress) trial 0 restarts at iteration 2 too."""
    hp = GaussianHyperPolicy(torch.zeros(2, 1, dtype=D64), 0.05)
    opt = Restarts(hp, patience=2, tau0=1.0, fresh_eta=True, keep_best=False, eta0_std=1.0, seed=7, ties_are_progress=True)
    seq = [[[25.0, 1000.0], [-17.43, -17.43]], [[1000.0, 300.0], [-17.43, -17.43]], [[1000.0, 1000.0], [-17.43, -17.43]],
           [[1000.0, 1000.0], [-9.0, -12.0]]]
    outs = [opt.after_step(_Stand(hp), _records(r, it), None, {}) for it, r in enumerate(seq)]
    assert [o["restarted"].tolist() for o in outs] == [[False, False], [False, False], [False, True], [False, False]]
    assert opt.low.tolist() == [25.0, -12.0] and opt.stale.tolist() == [0, 0]
    assert hp.tau.detach()[0].item() == 0.05  # the capped search untouched
    hp = GaussianHyperPolicy(torch.zeros(2, 1, dtype=D64), 0.05)
    plain = Restarts(hp, patience=2, tau0=1.0, fresh_eta=True, keep_best=False, eta0_std=1.0, seed=7)  # the default
    outs = [plain.after_step(_Stand(hp), _records(r, it), None, {}) for it, r in enumerate(seq)]
    assert [o["restarted"].tolist() for o in outs] == [[False, False], [False, False], [True, True], [False, False]]


# ---------------------------------------------------------------------------- Restarts
def _restart_case(fresh_eta, keep_best, last_iteration=3, skip_late=False, last_returns=(1.0, 1.0)):
    hp = GaussianHyperPolicy(torch.tensor([[0.5], [-0.7]], dtype=D64), 0.05)
    opt = Restarts(hp, patience=2, tau0=1.0, fresh_eta=fresh_eta, keep_best=keep_best, eta0_std=1.0, seed=7,
                   last_iteration=last_iteration, skip_late=skip_late)
    # trial 0 beats its best every iteration; trial 1 not after its first: it restarts at iteration 2
    seq = [[[1.0, 0.0], [5.0, 4.0]], [[2.0, 0.0], [4.5, 1.0]], [[3.0, 0.0], [4.0, 4.9]], [[4.0, 0.0], list(last_returns)]]
    outs = [opt.after_step(_Stand(hp), _records(r, it), None, {}) for it, r in enumerate(seq)]
    return hp, opt, outs


def test_restarts_widen_tau_around_eta_after_patience_iterations():
    hp, opt, outs = _restart_case(fresh_eta=False, keep_best=False)
    assert [o["restarted"].tolist() for o in outs] == [[False, False], [False, False], [False, True], [False, False]]
    assert torch.equal(hp.eta.detach(), torch.tensor([[0.5], [-0.7]], dtype=D64))  # η kept
    assert torch.equal(hp.tau.detach(), torch.tensor([[0.05], [1.0]], dtype=D64))  # τ ← max(τ, τ₀) for trial 1 only
    assert opt.incumbent is None and "ended_on_best" not in outs[-1]


def test_restarts_skip_late_start_no_search_the_run_cannot_judge():
    """Patience 2: trial 1 is due at iteration 2. With the run's last update at iteration 3, one
    iteration is left after it (< 2): ``skip_late`` holds it (τ, η untouched, bit for bit) and it
    stays due, ``stale`` counting on. With the last update at 4 two are left: it restarts as
    without the option. Without ``last_iteration`` the option is refused."""
    hp, opt, outs = _restart_case(fresh_eta=True, keep_best=False, skip_late=True)
    assert [o["restarted"].tolist() for o in outs] == [[False, False]] * 4
    assert torch.equal(hp.tau.detach(), torch.full((2, 1), 0.05, dtype=D64))
    assert torch.equal(hp.eta.detach(), torch.tensor([[0.5], [-0.7]], dtype=D64))
    assert opt.stale.tolist() == [0, 3]
    hp, opt, outs = _restart_case(fresh_eta=True, keep_best=False, skip_late=True, last_iteration=4)
    assert [o["restarted"].tolist() for o in outs] == [[False, False], [False, False], [False, True], [False, False]]
    with pytest.raises(ValueError, match="last_iteration"):
        Restarts(GaussianHyperPolicy(torch.zeros(1, 1, dtype=D64), 0.05), patience=2, tau0=1.0, skip_late=True)


def test_restarts_with_fresh_eta_draw_from_the_restart_stream():
    hp, opt, outs = _restart_case(fresh_eta=True, keep_best=False)
    fresh = torch.randn((2, 1), generator=derived_generator(7, "restart", 2), dtype=D64)
    assert torch.equal(hp.eta.detach(), torch.tensor([[0.5], [fresh[1, 0].item()]], dtype=D64))
    assert opt.best_return.tolist() == [4.0, 1.0]  # trial 1's new search judged by its own best


def test_restarts_keep_best_end_each_trial_on_its_best_ended_search():
    hp, opt, outs = _restart_case(fresh_eta=True, keep_best=True)
    # trial 1's search ended at iteration 2 with score mean(4, 4.9) at ρ = (−0.7, 0.05); its last
    # search scores 1 < 4.45, so the last iteration sends it back; trial 0 never ended a search
    assert opt.incumbent[0].tolist() == [-math.inf, 4.45]
    assert outs[-1]["ended_on_best"].tolist() == [False, True]
    assert torch.equal(hp.eta.detach(), torch.tensor([[0.5], [-0.7]], dtype=D64))
    assert torch.equal(hp.tau.detach(), torch.tensor([[0.05], [0.05]], dtype=D64))


def test_restarts_keep_best_a_tie_stays_on_the_last_search():
    """Sent back only where the kept search scored strictly higher: trial 1's last search scores
    mean(4, 4.9) = 4.45, its kept one the same, and it stays on the last (its fresh η, τ = τ₀),
    as keep_best_search keeps the incumbent on a tie: neither replaces the other on equal scores."""
    hp, opt, outs = _restart_case(fresh_eta=True, keep_best=True, last_returns=(4.0, 4.9))
    assert opt.incumbent[0].tolist() == [-math.inf, 4.45]
    assert outs[-1]["ended_on_best"].tolist() == [False, False]
    fresh = torch.randn((2, 1), generator=derived_generator(7, "restart", 2), dtype=D64)
    assert torch.equal(hp.eta.detach(), torch.tensor([[0.5], [fresh[1, 0].item()]], dtype=D64))
    assert torch.equal(hp.tau.detach(), torch.tensor([[0.05], [1.0]], dtype=D64))


def test_restarts_end_nowhere_before_the_last_iteration():
    hp, opt, outs = _restart_case(fresh_eta=True, keep_best=True, last_iteration=9)
    assert all("ended_on_best" not in o for o in outs)
    assert hp.tau.detach()[1].item() == 1.0  # still the restarted search


def test_restarts_keep_best_remaps_the_kept_search_into_the_present_observation_map():
    """With the linear policy's normaliser, the search sent back at the end acts as it did under
    the map it was learned in: a = Wᵀ(s − μ)/σ + b is the same for every s after the map moved
    (without the remap the stored η would mean another policy: a kept search on
    InvertedPendulum-v5 that balanced for 1000 steps scored 26 at the end)."""
    from pgpe_rl.envs import ObservationNormalizer

    o, k = 2, 1
    norm = ObservationNormalizer(o, trials=2)
    eta0 = torch.tensor([[0.5, -0.2, 0.1], [-0.7, 0.3, 0.4]], dtype=D64)
    hp = GaussianHyperPolicy(eta0.clone(), 0.05)
    opt = Restarts(hp, patience=2, tau0=1.0, fresh_eta=True, keep_best=True, eta0_std=1.0, seed=7, last_iteration=3,
                   normalizer=norm, action_dim=k)
    map_a = (torch.tensor([[0.0, 0.0], [1.0, -2.0]], dtype=D64), torch.tensor([[1.0, 1.0], [2.0, 0.5]], dtype=D64))
    map_b = (torch.tensor([[0.3, 0.1], [1.5, -1.0]], dtype=D64), torch.tensor([[1.2, 0.9], [3.0, 0.25]], dtype=D64))
    seq = [[[1.0, 0.0], [5.0, 4.0]], [[2.0, 0.0], [4.5, 1.0]], [[3.0, 0.0], [4.0, 4.9]], [[4.0, 0.0], [1.0, 1.0]]]
    for it, r in enumerate(seq):
        norm.loc.copy_((map_a if it < 3 else map_b)[0])  # the map moves before the last iteration
        norm.scale.copy_((map_a if it < 3 else map_b)[1])
        out = opt.after_step(_Stand(hp), _records(r, it), None, {})
    assert out["ended_on_best"].tolist() == [False, True]
    s = torch.randn(50, o, generator=torch.Generator().manual_seed(0), dtype=D64)

    def act(theta, loc, scale):
        return ((s - loc) / scale) @ theta[:o].view(o, k) + theta[o:]

    kept = act(eta0[1], map_a[0][1], map_a[1][1])  # trial 1's search ended at iteration 2 at η = eta0[1]
    assert torch.allclose(act(hp.eta.detach()[1], map_b[0][1], map_b[1][1]), kept, rtol=1e-12, atol=1e-12)
    assert not torch.allclose(act(eta0[1], map_b[0][1], map_b[1][1]), kept)  # the stored η alone would not
    assert torch.equal(hp.eta.detach()[0], eta0[0])  # trial 0 never ended a search: untouched
    tau_b = hp.tau.detach()[1]
    assert torch.allclose(tau_b[:o], 0.05 * map_b[1][1] / map_a[1][1])  # W's marginal scale follows σ′/σ
    assert opt.state_dict()["incumbent_map"][0][1].tolist() == map_a[0][1].tolist()


def test_restarts_state_round_trips():
    _, opt, _ = _restart_case(fresh_eta=True, keep_best=True)
    hp = GaussianHyperPolicy(torch.zeros(2, 1, dtype=D64), 1.0)
    other = Restarts(hp, patience=2, tau0=1.0, fresh_eta=True, keep_best=True)
    other.load_state_dict(opt.state_dict())
    assert torch.equal(other.best_return, opt.best_return) and torch.equal(other.stale, opt.stale)
    assert torch.equal(other.low, opt.low)
    older = {k: v for k, v in opt.state_dict().items() if k != "low"}  # a checkpoint from before the low was kept
    other.load_state_dict(older)
    assert torch.equal(other.low, opt.best_return)
    assert all(torch.equal(a, b) for a, b in zip(other.incumbent, opt.incumbent))
    with pytest.raises(ValueError, match="patience"):
        Restarts(hp, patience=0, tau0=1.0)


# ---------------------------------------------------------------------------- the options a config switches on
def test_the_config_switches_on_the_options_in_the_order_they_act():
    assert iteration_options(compose_cfg(), GaussianHyperPolicy(torch.zeros(1, 1, dtype=D64))) == []
    cfg = compose_cfg("algo=iw_pgpe_ob_plus")
    opts = iteration_options(cfg, GaussianHyperPolicy(torch.zeros(1, 1, dtype=D64)))
    assert [type(o) for o in opts] == [ReweightedSteps, PlateauGrowth, Restarts]
    assert (opts[0].steps, opts[1].growth, opts[2].patience, opts[2].last_iteration) == (8, 4.0, 5, cfg.iterations - 1)
    assert not opts[2].ties_are_progress
    cfg = compose_cfg("algo=iw_pgpe_ob_plus", "algo.restart.ties_are_progress=true")
    assert iteration_options(cfg, GaussianHyperPolicy(torch.zeros(1, 1, dtype=D64)))[2].ties_are_progress


@pytest.mark.parametrize("overrides, expected", [
    (("algo=iw_pgpe_ob_plus",), False),  # the thesis' tasks: off (mountain car's quantised returns)
    (("algo=iw_pgpe_ob_plus", "env=reach_2dof"), False),
    (("algo=iw_pgpe_ob_plus", "env=gym"), True),  # env.default_ties_are_progress: a return cap
    (("algo=iw_pgpe_ob_plus", "env=gym_pendulum"), True),
    (("algo=iw_pgpe_ob_plus", "env=torchrl", "env.make=pgpe_rl.envs.examples:point"), True),
    (("algo=iw_pgpe_ob_plus", "env=gym", "algo.restart.ties_are_progress=false"), False),  # explicit wins
    (("algo=iw_pgpe_ob_plus", "algo.restart.ties_are_progress=true"), True),
])
def test_ties_are_progress_null_takes_the_tasks_default(overrides, expected):
    cfg = compose_cfg(*overrides)
    assert ties_are_progress(cfg) is expected
    restarts = [o for o in iteration_options(cfg, GaussianHyperPolicy(torch.zeros(1, 1, dtype=D64))) if isinstance(o, Restarts)]
    assert restarts[0].ties_are_progress is expected


@pytest.mark.parametrize("overrides, expected", [
    (("algo=iw_pgpe_ob_plus",), 0.0),  # off by default, on every task
    (("algo=iw_pgpe_ob_plus", "env=gym"), 0.0),
    (("algo=iw_pgpe_ob_plus", "algo.optim.direction_average=0.5"), 0.5),
    (("algo=iw_pgpe_ob", "algo.optim.direction_average=0"), 0.0),  # the thesis' step: 0 is allowed
])
def test_direction_average_reaches_the_runs_optimizer(tmp_path, overrides, expected):
    env = () if any(o.startswith("env=") for o in overrides) else ("env=toy",)
    cfg = compose_cfg(*overrides, *env, "trials=1", "episodes=2", "iterations=1", "eval_episodes=1", "logger=none")
    run = _Run(cfg, str(tmp_path))
    assert run.opts[0].param_groups[0].get("average", 0.0) == expected


def test_direction_average_out_of_range_or_without_the_trust_region_is_refused():
    for bad in ("1.0", "-0.1"):
        with pytest.raises(ConfigError, match=r"algo\.optim\.direction_average"):
            validate(compose_cfg("algo=iw_pgpe_ob_plus", f"algo.optim.direction_average={bad}"))
    with pytest.raises(ConfigError, match=r"algo\.optim\.direction_average.*kind=trust_region, not normalized"):
        validate(compose_cfg("algo=iw_pgpe_ob", "algo.optim.direction_average=0.5"))
    validate(compose_cfg("algo=iw_pgpe_ob", "algo.optim.direction_average=0.0"))  # 0 is off, allowed anywhere


def test_training_with_a_direction_average_acts_and_resumes_bit_identical(tmp_path):
    """IW-PGPE-OB+ with the average on the toy: ρ differs from the run without it (the option acts),
    the average is in the checkpoint's optimizer state, and a run resumed from iteration 4 ends
    with the uninterrupted run's ρ."""
    args = ("algo=iw_pgpe_ob_plus", "env=toy", "trials=3", "episodes=4", "iterations=6", "eval_episodes=2", "logger=none")
    ref = train(compose_cfg(*args, "algo.optim.direction_average=0.9"), run_dir=str(tmp_path / "ref"))
    off = train(compose_cfg(*args), run_dir=str(tmp_path / "off"))
    assert not torch.equal(ref.params["eta"], off.params["eta"])
    (state,) = latest_checkpoint(str(tmp_path / "ref"))["optimizer"]  # one optimizer over (η, τ)
    avg = state["state"][0]["average_eta"]
    assert avg.shape == ref.params["eta"].shape and bool(avg.abs().gt(0).any())
    _drop_last_checkpoint(str(tmp_path / "ref"), 5)
    res = train(compose_cfg(f"resume={tmp_path / 'ref'}"))
    for k in ref.params:
        assert torch.equal(ref.params[k], res.params[k]), k


def test_a_separate_tau_step_reaches_the_runs_optimizer_acts_and_is_refused_where_it_has_no_meaning(tmp_path):
    """algo.optim.separate_tau_step: off by default (IW-PGPE-OB+ on every task), on it reaches the
    run's FisherNormalizedAscent and changes ρ; refused without the trust region, with a τ
    stepped by SGD (tau_lr) and with the direction average, naming the key."""
    args = ("algo=iw_pgpe_ob_plus", "env=toy", "trials=3", "episodes=4", "iterations=4", "eval_episodes=2", "logger=none")
    assert _Run(compose_cfg(*args), str(tmp_path / "a")).opts[0].separate_tau is False
    assert _Run(compose_cfg(*args, "algo.optim.separate_tau_step=true"), str(tmp_path / "b")).opts[0].separate_tau is True
    on = train(compose_cfg(*args, "algo.optim.separate_tau_step=true"), run_dir=str(tmp_path / "on"))
    off = train(compose_cfg(*args), run_dir=str(tmp_path / "off"))
    assert not torch.equal(on.params["eta"], off.params["eta"])  # (τ is at its 20 % bound per iteration in both)
    for extra, why in ((("algo=iw_pgpe_ob",), "a form of algo.optim.kind=trust_region, not normalized"),
                       (("algo=iw_pgpe_ob_plus", "algo.optim.tau_lr=0.1"), "not with algo.optim.tau_lr"),
                       (("algo=iw_pgpe_ob_plus", "algo.optim.direction_average=0.5"), "not combined with algo.optim.direction_average")):
        with pytest.raises(ConfigError, match=rf"algo\.optim\.separate_tau_step.*{why}"):
            validate(compose_cfg(*extra, "algo.optim.separate_tau_step=true"))


def test_an_env_default_of_ties_are_progress_needs_no_restarts():
    """env=gym's default applies to restarts only: a method without them validates and has none."""
    cfg = compose_cfg("algo=iw_pgpe_ob", "env=gym")
    validate(cfg)
    assert ties_are_progress(cfg) is False


# ---------------------------------------------------------------------------- in training
def test_training_widens_tau_after_a_plateau_iteration(tmp_path):
    """Mountain car from a narrow p(θ|ρ): the first iteration's returns are all the floor for
    some trials; there τ doubles (the gradient is zero), elsewhere the update is the plain one."""
    args = ("algo=truncated_iw_pgpe_ob", "trials=6", "iterations=1", "eval_episodes=1", "logger=none", "algo.explore.tau0=0.3")
    grow = _Run(compose_cfg(*args, "algo.explore.growth=2.0"), str(tmp_path / "a"))
    plain = _Run(compose_cfg(*args), str(tmp_path / "b"))
    batch, out = grow.iterate(0)
    plain.iterate(0)
    flat = (batch.returns == batch.returns[..., :1]).all(-1)
    assert flat.any() and not flat.all(), batch.returns  # both cases occur
    assert torch.equal(out["plateau"], flat)
    torch.testing.assert_close(grow.params.tau.detach()[flat], torch.full_like(grow.params.tau.detach()[flat], 0.6), rtol=0, atol=1e-15)
    assert torch.equal(grow.params.tau.detach()[~flat], plain.params.tau.detach()[~flat])
    assert torch.equal(grow.params.eta.detach(), plain.params.eta.detach())


def _drop_last_checkpoint(run_dir, iteration):
    for last in sorted(glob.glob(os.path.join(run_dir, "checkpoints", "ckpt_*.pt")))[-1:]:
        os.unlink(last)
    assert latest_checkpoint(run_dir)["iteration"] == iteration


def test_training_restart_keep_best_ends_each_trial_on_its_best_search(tmp_path):
    """Patience 1 on the toy: trials restart often; the last update sends each trial back to the
    best search it ended (by the mean return of the iteration it ended at) unless the last search
    scores higher, and the checkpoint carries the incumbent (a resumed run ends on the same ρ)."""
    import pgpe_rl.estimators as E

    iters = 8
    args = ("algo=iw_pgpe_ob_plus", "env=toy", "trials=6", "episodes=4", f"iterations={iters}", "eval_episodes=2",
            "logger=none", "algo.restart.patience=1", "algo.restart.fresh_eta=true", "algo.restart.keep_best=true")
    run = _Run(compose_cfg(*args), str(tmp_path / "probe"))
    best = torch.full((6,), -math.inf, dtype=D64)
    best_rho = [None] * 6
    real = E.stagnation_restart
    for it in range(iters):
        pre = {}

        def spy(*a, **k):
            pre["eta"], pre["tau"] = run.params.eta.detach().clone(), run.params.tau.detach().clone()
            return real(*a, **k)

        E.stagnation_restart = spy
        try:
            batch, out = run.iterate(it)
        finally:
            E.stagnation_restart = real
        score = batch.records["return"].reshape(6, -1).mean(-1)
        for m in range(6):
            if out["restarted"][m] and score[m] > best[m]:
                best[m], best_rho[m] = score[m], (pre["eta"][m], pre["tau"][m])
    back = out["ended_on_best"]
    last = torch.where(out["restarted"], torch.full_like(score, -math.inf), score)
    assert torch.equal(back, best > last)
    assert back.any() and not back.all(), back  # both cases occur in this run
    for m in range(6):
        if back[m]:
            assert torch.equal(run.params.eta.detach()[m], best_rho[m][0]) and torch.equal(run.params.tau.detach()[m], best_rho[m][1])
    assert torch.equal(run.option("restart").incumbent[0], best)

    ref = train(compose_cfg(*args), run_dir=str(tmp_path / "ref"))
    for k in ref.params:
        assert torch.equal(ref.params[k], run.params.state_dict()[k]), k  # train() = the loop above
    _drop_last_checkpoint(str(tmp_path / "ref"), iters - 1)
    res = train(compose_cfg(f"resume={tmp_path / 'ref'}"))
    for k in ref.params:
        assert torch.equal(ref.params[k], res.params[k]), k


def test_training_restart_redraws_eta_and_resumes_bit_identical(tmp_path):
    """The toy task with patience 1 restarts trials during the run; the restart state is in the
    checkpoint, so a resumed run ends with the uninterrupted run's ρ."""
    args = ("algo=iw_pgpe_ob_plus", "env=toy", "trials=4", "episodes=4", "iterations=6", "eval_episodes=2", "logger=none",
            "algo.restart.patience=1", "algo.restart.fresh_eta=true", "algo.restart.keep_best=false")
    run = _Run(compose_cfg(*args), str(tmp_path / "probe"))
    seen = False
    for it in range(6):
        eta_before = run.params.eta.detach().clone()
        _, out = run.iterate(it)
        r = out["restarted"]
        if bool(r.any()):
            seen = True
            assert (run.params.tau.detach()[r] >= 1.0).all()  # τ back to at least τ₀ = 1
            assert not torch.equal(run.params.eta.detach()[r], eta_before[r])  # a fresh η
    assert seen, "patience 1 should restart some trial within 6 iterations"

    ref = train(compose_cfg(*args), run_dir=str(tmp_path / "ref"))
    ckpt = latest_checkpoint(str(tmp_path / "ref"))
    assert set(ckpt["options"]) == {"reweighted_steps", "plateau_growth", "restart"}
    assert set(ckpt["options"]["restart"]) == {"best_return", "low", "stale"}  # no incumbent without keep_best
    _drop_last_checkpoint(str(tmp_path / "ref"), 5)
    res = train(compose_cfg(f"resume={tmp_path / 'ref'}"))
    for k in ref.params:
        assert torch.equal(ref.params[k], res.params[k]), k


# ---------------------------------------------------------------------------- checkpoints of the flat layout
_FLAT = {  # new key → the key of the flat algo layout before the split (pgpe_rl.config._MOVED reversed)
    ("optim", "kind"): "optimizer", ("optim", "lr"): "lr", ("optim", "momentum"): "momentum",
    ("optim", "max_speed"): "max_speed", ("optim", "tau_lr"): "tau_lr", ("optim", "tau_max_change"): "tau_max_change",
    ("optim", "lr_decay"): "lr_decay", ("optim", "updates_per_iteration"): "updates_per_iteration",
    ("optim", "min_ess"): "min_ess", ("explore", "tau0"): "tau0", ("explore", "tau_floor"): "tau_floor",
    ("explore", "eta0_std"): "eta0_std", ("explore", "growth"): "explore_growth", ("explore", "tau_max"): "explore_tau_max",
    ("restart", "patience"): "restart_patience", ("restart", "fresh_eta"): "restart_eta", ("restart", "keep_best"): "restart_keep_best",
}


def _as_flat_layout(state: dict) -> dict:
    """A checkpoint state as the code before the split wrote it: the flat algo keys, no store
    section, the restart state under "restart" (with an incumbent always), no "options"."""
    from omegaconf import OmegaConf

    plain = OmegaConf.to_container(OmegaConf.create(state["config_yaml"]))
    algo = plain["algo"]
    for (section, key), old in _FLAT.items():
        algo[old] = algo[section].pop(key)
    for added in ("ties_are_progress", "skip_late"):  # added after the split: no flat name
        algo["restart"].pop(added)
    for added in ("direction_average", "separate_tau_step"):
        algo["optim"].pop(added)
    for section in ("optim", "explore", "restart"):
        assert not algo.pop(section)
    plain.pop("store")
    state = {k: v for k, v in state.items() if k not in ("format_version", "iteration", "checksum", "options")} | {
        "config_yaml": OmegaConf.to_yaml(OmegaConf.create(plain))}
    return state


def test_a_checkpoint_of_the_flat_layout_resumes_bit_identical(tmp_path):
    """The run's checkpoint at iteration 5 rewritten in the layout before the split (config keys and
    restart state) resumes to the uninterrupted run's ρ: the keys are migrated on reading and the
    restart state taken from its old place."""
    args = ("algo=iw_pgpe_ob_plus", "env=toy", "trials=4", "episodes=4", "iterations=6", "eval_episodes=2", "logger=none",
            "algo.restart.patience=1")
    ref = train(compose_cfg(*args), run_dir=str(tmp_path / "ref"))
    state = load_checkpoint(os.path.join(tmp_path, "ref", "checkpoints", "ckpt_00000005.pt"))
    flat = _as_flat_layout(state)
    assert "restart_patience: 1" in flat["config_yaml"] and "optim:" not in flat["config_yaml"]
    flat["restart"] = dict(state["options"]["restart"])
    save_checkpoint(str(tmp_path / "old"), flat, iteration=5)
    res = train(compose_cfg(f"resume={tmp_path / 'old'}"))
    for k in ref.params:
        assert torch.equal(ref.params[k], res.params[k]), k
    resumed = latest_checkpoint(str(tmp_path / "old"))  # written by the new layout
    assert "restart" not in resumed and torch.equal(resumed["options"]["restart"]["stale"], latest_checkpoint(str(tmp_path / "ref"))["options"]["restart"]["stale"])
    assert "  optim:\n    kind: trust_region\n" in resumed["config_yaml"]


FIXTURE = os.path.join(REPO, "tests", "training", "data", "old_layout_ckpt_00000011.pt")


def test_a_checkpoint_written_by_the_code_before_the_split_resumes(tmp_path):
    """tests/training/data/old_layout_ckpt_00000011.pt was written by the trainer before the split
    (commit c1175e3: algo=iw_pgpe_ob_plus env=toy trials=2 episodes=4 iterations=12
    eval_episodes=2 eval_every=4 logger=none algo.restart_patience=2; iteration 11 of 12). It
    resumes: its config's keys are migrated, the restart state is taken from its old place, and
    the last iteration gives what the same checkpoint rewritten in the new layout gives."""
    import shutil

    from pgpe_rl.config import from_yaml

    state = load_checkpoint(FIXTURE)
    assert "restart" in state and "options" not in state and "restart_patience: 2" in state["config_yaml"]
    cfg = from_yaml(state["config_yaml"])
    assert (cfg.algo.optim.kind, cfg.algo.optim.lr, cfg.algo.optim.updates_per_iteration) == ("trust_region", 0.5, 8)
    assert (cfg.algo.explore.growth, cfg.algo.restart.patience, cfg.algo.restart.fresh_eta, cfg.algo.restart.keep_best) == (4.0, 2, True, True)
    assert cfg.store.keep_trajectories  # a section added since: its default

    run = _Run(cfg, str(tmp_path / "probe"))
    assert run.load_state(state) == 11
    restart = run.option("restart")
    assert torch.equal(restart.best_return, state["restart"]["best_return"]) and torch.equal(restart.stale, state["restart"]["stale"])
    assert all(torch.equal(a, b) for a, b in zip(restart.incumbent, state["restart"]["incumbent"]))

    old_dir = tmp_path / "old" / "checkpoints"
    old_dir.mkdir(parents=True)
    shutil.copy(FIXTURE, old_dir / "ckpt_00000011.pt")
    old = train(compose_cfg(f"resume={tmp_path / 'old'}"))
    new_state = {k: v for k, v in state.items() if k not in ("format_version", "iteration", "checksum", "restart")}
    from pgpe_rl.config import to_yaml

    new_state |= {"config_yaml": to_yaml(cfg), "options": {"restart": state["restart"]}}
    save_checkpoint(str(tmp_path / "new"), new_state, iteration=11)
    new = train(compose_cfg(f"resume={tmp_path / 'new'}"))
    assert old.expected_return.shape == (4, 2)  # evaluations 0, 4, 8, 12
    for k in old.params:
        assert torch.equal(old.params[k], new.params[k]), k
