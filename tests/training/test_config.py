"""Bad configs exit ≠ 0 naming the offending key, before any env or writer exists; -m over seeds."""

from __future__ import annotations

import os

import pytest

from pgpe_rl.config import ConfigError, TrainConfig, validate

from ._util import cli, compose_cfg

# (overrides, text the error must contain: the full key)
BAD = [
    (["+algo.lrr=0.1"], "algo.lrr"),  # misspelt key (added)
    (["algo.lrr=0.1"], "algo.lrr"),  # misspelt key (overridden)
    (["+env.force=0.3"], "env.force"),
    (["algo.lr=fast"], "algo.lr"),  # wrong type
    (["episodes=ten"], "episodes"),
    (["algo.symmetric=maybe"], "algo.symmetric"),
    (["algo.lr=-1"], "algo.lr=-1.0"),  # out of range
    (["episodes=0"], "episodes=0"),
    (["algo=pgpe_ob_sys", "episodes=9"], "episodes=9"),  # odd N with symmetric sampling
    (["env.gamma=1.5"], "env.gamma=1.5"),
    (["algo.window=0"], "algo.window=0"),
    (["algo.tau0=0"], "algo.tau0=0.0"),
    (["algo.baseline=moving", "algo.weighting=importance"], "algo.baseline='moving'"),
    (["algo.baseline=mean"], "algo.baseline='mean'"),
    (["env.name=nowhere"], "env.name='nowhere'"),
    (["trials=0"], "trials=0"),
    (["algo.truncation=0"], "algo.truncation=0.0"),
    (["algo=nonexistent"], "algo"),  # no such config group option
]


def test_bad_configs_exit_nonzero_naming_the_key(tmp_path):
    procs = []
    for i, (overrides, _) in enumerate(BAD):
        run = tmp_path / f"run{i}"
        procs.append(cli([*overrides, f"hydra.run.dir={run}", f"out_dir={run}"], cwd=str(tmp_path)))
    for (overrides, key), p, i in zip(BAD, procs, range(len(BAD))):
        out, _ = p.communicate(timeout=900)
        assert p.returncode != 0, (overrides, out)
        assert key in out, (overrides, key, out[-2000:])
        run = tmp_path / f"run{i}"
        made = set(os.listdir(run)) if run.exists() else set()
        assert not made & {"tb", "checkpoints", "scalars.csv", "config.yaml"}, (overrides, made)


def test_validate_names_the_full_key_in_process():
    cfg = compose_cfg("algo.xi=1.5")
    with pytest.raises(ConfigError, match=r"algo\.xi=1\.5: must be in \(0, 1\]"):
        validate(cfg)
    validate(TrainConfig())  # the schema's defaults are valid


def test_multirun_over_seeds(tmp_path):
    sweep = tmp_path / "sweep"
    p = cli(["-m", "seed=0,1", "env=toy", "trials=1", "episodes=4", "iterations=2", "eval_episodes=2",
             "logger.progress=false", f"hydra.sweep.dir={sweep}"], cwd=str(tmp_path))
    out, _ = p.communicate(timeout=900)
    assert p.returncode == 0, out
    for s in (0, 1):
        run = sweep / f"seed{s}"
        assert (run / "checkpoints").is_dir() and (run / "learning_curve.png").exists(), sorted(os.listdir(sweep))
        assert f"seed: {s}" in (run / "config.yaml").read_text()


@pytest.mark.parametrize("overrides,message", [
    (["algo.update_rule=newton"], r"algo\.update_rule='newton': must be one of gradient, natural, em"),
    (["algo.update_rule=natural"], r"algo\.update_rule='natural': eNAC is a method of the Gaussian policy"),
    (["algo=tiw_enac", "algo.baseline=optimal"], r"algo\.baseline='optimal': eNAC takes no baseline"),
    (["algo=r3", "algo.self_normalize=true"], r"algo\.self_normalize=True: the EM update .* invariant to the scale"),
    (["algo=r3", "algo.reward_transform=square"], r"algo\.reward_transform='square': must be one of shift, exp, none"),
    (["algo=r3", "algo.iw_flatten=1.5"], r"algo\.iw_flatten=1\.5: must be in \[0, 1\]"),
    (["algo=rwr", "algo.reward_beta=0"], r"algo\.reward_beta=0\.0: must be > 0"),
    (["algo=tiw_enac", "algo.ridge=-1"], r"algo\.ridge=-1\.0: must be ≥ 0"),
    (["algo=rwr", "algo.truncation=2"], r"algo\.weighting='none': algo\.truncation"),
    (["algo=r3", "algo.updates_per_iteration=2"], r"algo\.updates_per_iteration=2: the EM update .* one update per iteration"),
    (["algo=iw_reinforce_ob", "algo.explore_growth=2"], r"algo\.explore_growth=2\.0: .* PGPE family"),
    (["algo=iw_pgpe_ob_plus", "algo.natural=true"], r"algo\.natural=True: optimizer=trust_region"),
    (["algo=iw_pgpe_ob_plus", "algo.explore_growth=1"], r"algo\.explore_growth=1\.0: must be > 1"),
    (["algo=iw_pgpe_ob_plus", "algo.min_ess=0"], r"algo\.min_ess=0\.0: must be in \(0, 1\]"),
    (["algo=iw_pgpe_ob_plus", "algo.restart_patience=0"], r"algo\.restart_patience=0: must be ≥ 1"),
    (["algo=reinforce_ob", "algo.restart_patience=5"], r"algo\.restart_patience=5: restarts of τ are an option of the PGPE family"),
    (["algo=iw_pgpe_ob_plus", "algo.restart_patience=null", "algo.restart_keep_best=true"],
     r"algo\.restart_eta=True: applies to restarts: set algo\.restart_patience too"),
    (["algo=iw_pgpe_ob", "algo.restart_keep_best=true"], r"algo\.restart_keep_best=True: applies to restarts"),
])
def test_comparator_options_are_validated_in_process(overrides, message):
    with pytest.raises(ConfigError, match=message):
        validate(compose_cfg(*overrides))
