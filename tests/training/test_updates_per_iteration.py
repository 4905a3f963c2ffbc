"""Several importance-weighted steps per iteration (algo.optim.updates_per_iteration, algo.optim.min_ess)."""

from __future__ import annotations

import pytest
import torch

from pgpe_rl.config import ConfigError, validate
from pgpe_rl.train import _Run

from ._util import compose_cfg


def _cfg(*extra: str):
    return compose_cfg("algo=truncated_iw_pgpe_ob", "env=toy", "trials=2", "episodes=6", "iterations=1", "eval_episodes=2", "logger=none", *extra)


def _after_one_iteration(cfg, tmp_path, name: str) -> _Run:
    run = _Run(cfg, str(tmp_path / name))
    run.iterate(0)
    return run


def _reference_steps(cfg, tmp_path, k: int) -> _Run:
    """K steps written out with the public pieces: the loss of the window at the current ρ, the
    optimizer's step, the bound on τ's change since the iteration began, the τ floor — the rule
    the option claims to follow."""
    run = _Run(cfg, str(tmp_path / f"ref{k}"))
    run.store.add(run.collect(0).records)
    window = run.store.read()
    start = run.params.tau.detach().clone()
    for _ in range(k):
        for opt in run.opts:
            opt.zero_grad(set_to_none=True)
        run.loss(window)["loss_pgpe"].backward()
        for opt in run.opts:
            opt.step()
        run.params.clamp_tau_(start, cfg.algo.optim.tau_max_change)
    return run


@pytest.mark.parametrize("optimizer", ["normalized", "trust_region", "clipup"])
def test_k_steps_are_k_reweighted_steps_on_the_same_window(tmp_path, optimizer):
    cfg = _cfg(f"algo.optim.kind={optimizer}", "algo.optim.updates_per_iteration=3", "algo.optim.tau_max_change=0.3")
    run = _after_one_iteration(cfg, tmp_path, "k3")
    ref = _reference_steps(cfg, tmp_path, 3)
    one = _reference_steps(cfg, tmp_path, 1)
    for p, q, r in zip(run.params.parameters(), ref.params.parameters(), one.params.parameters()):
        assert torch.equal(p, q)
        assert not torch.equal(p, r)  # the extra steps moved ρ


def test_tau_max_change_bounds_the_whole_iteration(tmp_path):
    cfg = _cfg("algo.optim.kind=trust_region", "algo.optim.lr=2.0", "algo.optim.updates_per_iteration=5", "algo.optim.tau_max_change=0.05")
    run = _Run(cfg, str(tmp_path / "r"))
    tau0 = run.params.tau.detach().clone()
    run.iterate(0)
    change = (run.params.tau.detach() / tau0 - 1).abs()
    assert change.max() <= 0.05 + 1e-12 and change.max() > 0.049  # bound reached, not exceeded


def test_min_ess_one_stops_after_the_first_step(tmp_path):
    """At ρ = ρ′ all weights are 1 (ESS = n); after a step they are not, so ESS < n."""
    run = _after_one_iteration(_cfg("algo.optim.updates_per_iteration=4", "algo.optim.min_ess=1.0"), tmp_path, "gated")
    one = _after_one_iteration(_cfg(), tmp_path, "one")
    for p, q in zip(run.params.parameters(), one.params.parameters()):
        assert torch.equal(p, q)


def test_min_ess_stops_each_trial_on_its_own_with_its_optimizer_state(tmp_path):
    base = ("algo.optim.kind=clipup", "algo.optim.lr=0.5")
    one = _after_one_iteration(_cfg(*base), tmp_path, "one")
    two = _after_one_iteration(_cfg(*base, "algo.optim.updates_per_iteration=2"), tmp_path, "two")
    out = one.loss(one.store.read())  # the ESS each trial sees before its second step
    frac = out["ess"] / float(out["n_records"])
    assert (frac[0] - frac[1]).abs() > 1e-3, frac
    gate = 0.5 * (frac[0] + frac[1]).item()
    gated = _after_one_iteration(_cfg(*base, "algo.optim.updates_per_iteration=2", f"algo.optim.min_ess={gate}"), tmp_path, "gated")
    go = int(torch.argmax(frac))
    stop = 1 - go
    for p, p1, p2 in zip(gated.params.parameters(), one.params.parameters(), two.params.parameters()):
        assert torch.equal(p[go], p2[go]) and torch.equal(p[stop], p1[stop])
        assert not torch.equal(p1[go], p2[go])
    v, v1, v2 = (r.opts[0].state[r.params.eta]["velocity"] for r in (gated, one, two))
    assert torch.equal(v[go], v2[go]) and torch.equal(v[stop], v1[stop])


def test_validation_of_the_options():
    with pytest.raises(ConfigError, match="algo.optim.updates_per_iteration.*importance"):
        validate(compose_cfg("algo=pgpe_ob", "algo.optim.updates_per_iteration=2"))
    with pytest.raises(ConfigError, match="algo.optim.updates_per_iteration"):
        validate(compose_cfg("algo.optim.updates_per_iteration=0"))
    with pytest.raises(ConfigError, match="algo.optim.min_ess"):
        validate(compose_cfg("algo.optim.min_ess=1.5"))
    with pytest.raises(ConfigError, match="algo.natural"):
        validate(compose_cfg("algo.optim.kind=trust_region", "algo.natural=true"))
    with pytest.raises(ConfigError, match="algo.optim.kind"):
        validate(compose_cfg("algo=reinforce_ob", "algo.optim.kind=trust_region"))
