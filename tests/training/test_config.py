"""Bad configs fail naming the offending key, before any env or writer exists; -m over seeds.

What the command does with them (nothing written, exit ≠ 0) is in test_cli.py."""

from __future__ import annotations

import importlib.util
import os
import re
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from pgpe_rl.config import ConfigError, TrainConfig, _float_keys, explore_start, validate

from ._util import cli, compose_cfg

# Hydra refuses these while composing, before it runs anything: (overrides, the full key)
NOT_COMPOSED = [
    (["algo.lrr=0.1"], "algo.lrr"),  # misspelt key (overridden)
    (["algo.optim.lr=fast"], "algo.optim.lr"),  # wrong type
    (["episodes=ten"], "episodes"),
    (["algo.symmetric=maybe"], "algo.symmetric"),
    (["algo=nonexistent"], "algo"),  # no such config group option
]

# A choice the StrEnum of its field does not list: OmegaConf refuses it while Hydra composes,
# naming the full key and the allowed values (no hand-written check): (override, key, allowed)
BAD_CHOICES = [
    ("algo.family=pgpe2", "algo.family", "pgpe, reinforce"),
    ("algo.baseline=mean", "algo.baseline", "none, moving, optimal, optimal_per_coordinate"),
    ("algo.weighting=iw", "algo.weighting", "none, naive, importance"),
    ("algo.optim.kind=rmsprop", "algo.optim.kind", "normalized, sgd, adam, clipup, trust_region"),
    ("algo.shaping=rank", "algo.shaping", "none, centered_rank"),
    ("algo.update_rule=newton", "algo.update_rule", "gradient, natural, em"),
    ("algo.reward_transform=square", "algo.reward_transform", "shift, exp, none"),
    ("algo.reuse_window=ess", "algo.reuse_window", "fixed, max_ess"),
    ("env.name=nowhere", "env.name", "toy, cartpole, mountain_car, reach_2dof, reach_4dof, reach_9dof, gym, torchrl"),
    ("env.features=rbf", "env.features", "auto, identity, identity_bias, cartpole_kernels, mountain_car_kernels"),
    ("env.dtype=float16", "env.dtype", "float32, float64"),
    ("policy.kind=rnn", "policy.kind", "linear, mlp"),
    ("collector.backend=dask", "collector.backend", "local, ray"),
]

# validate refuses these: (overrides, text the error must contain: the full key and the value)
BAD = [
    (["+algo.lrr=0.1"], "algo.lrr"),  # misspelt key (added)
    (["+env.force=0.3"], "env.force"),
    (["algo.optim.lr=-1"], "algo.optim.lr=-1.0"),  # out of range
    (["episodes=0"], "episodes=0"),
    (["algo=pgpe_ob_sys", "episodes=9"], "episodes=9"),  # odd N with symmetric sampling
    (["env.gamma=1.5"], "env.gamma=1.5"),
    (["algo.window=0"], "algo.window=0"),
    (["algo.explore.tau0=0"], "algo.explore.tau0=0.0"),
    (["algo.baseline=moving", "algo.weighting=importance"], "algo.baseline='moving'"),  # a choice reads as its string
    (["trials=0"], "trials=0"),
    (["algo.truncation=0"], "algo.truncation=0.0"),
]


@pytest.mark.parametrize("overrides,key", NOT_COMPOSED, ids=[" ".join(o) for o, _ in NOT_COMPOSED])
def test_hydra_refuses_to_compose_naming_the_key(overrides, key):
    with pytest.raises(Exception, match=re.escape(key)):
        compose_cfg(*overrides)


@pytest.mark.parametrize("override,key,allowed", BAD_CHOICES, ids=[o for o, _, _ in BAD_CHOICES])
def test_hydra_refuses_a_choice_not_listed_naming_the_key(override, key, allowed):
    with pytest.raises(Exception) as err:
        compose_cfg(override)
    text = f"{err.value}\n{err.value.__cause__}"  # what pgpe-train prints: Hydra's error and its cause
    assert re.search(rf"(?s)Invalid value '{override.split('=')[1]}', expected one of \[{allowed}\].*full_key: {re.escape(key)}\n", text), text


@pytest.mark.parametrize("override,key,allowed", BAD_CHOICES[:3], ids=[o for o, _, _ in BAD_CHOICES[:3]])
def test_validate_refuses_a_choice_not_listed_in_a_config_built_without_the_schema(default_cfg, override, key, allowed):
    """A config composed elsewhere (plain strings, e.g. a recipe's OmegaConf.create) meets the
    same StrEnums when validate re-merges it into the schema."""
    plain = OmegaConf.create(OmegaConf.to_container(default_cfg, enum_to_str=True))
    OmegaConf.update(plain, key, override.split("=")[1])
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: Invalid value"):
        validate(plain)


def test_choices_are_plain_strings_to_the_code_that_reads_them(default_cfg):
    """Each choice is a StrEnum member: equal to, hashed as and formatted as its string, so the
    comparisons of train.py and the loss modules' own checks read it as before, and the YAML a
    checkpoint stores round-trips."""
    import torch

    from pgpe_rl.config import Baseline, from_yaml, to_yaml
    from pgpe_rl.distributions import GaussianHyperPolicy
    from pgpe_rl.objectives import PGPELoss

    b = default_cfg.algo.baseline
    assert b is Baseline.optimal and b == "optimal" and isinstance(b, str)
    assert str(b) == f"{b}" == "optimal" and {"optimal": 1}[b] == 1 and b in ("optimal", "optimal_per_coordinate")
    assert getattr(torch, default_cfg.env.dtype) is torch.float32
    assert "  baseline: optimal\n" in to_yaml(default_cfg)
    again = from_yaml(to_yaml(default_cfg))
    assert again == default_cfg and again.algo.baseline is Baseline.optimal
    hp = GaussianHyperPolicy(torch.zeros(2, 3, dtype=torch.float64))
    assert PGPELoss(hp, baseline=b, weighting=default_cfg.algo.weighting).baseline_type == "optimal"


@pytest.mark.parametrize("overrides,key", BAD, ids=[" ".join(o) for o, _ in BAD])
def test_bad_values_are_refused_naming_the_key(overrides, key):
    with pytest.raises(ConfigError, match=re.escape(key)):
        validate(compose_cfg(*overrides))


FLOATS = _float_keys()


def test_the_float_keys_are_those_of_the_schema():
    keys = {k for k, _ in FLOATS}
    assert {"algo.explore.tau0", "algo.explore.eta0_std", "algo.optim.lr", "algo.explore.tau_floor", "algo.truncation", "env.gamma",
            "env.force_bound", "env.default_tau0", "env.default_eta0_std", "policy.action_scale", "collector.ray_cpus_per_worker"} <= keys
    assert "seed" not in keys and "algo.window" not in keys  # ints
    assert dict(FLOATS)["algo.optim.lr"] and dict(FLOATS)["algo.explore.tau0"]  # null allowed (the task's)
    assert not dict(FLOATS)["algo.explore.tau_floor"] and not dict(FLOATS)["env.default_tau0"]  # not


@pytest.fixture(scope="module")
def default_cfg():
    return compose_cfg()


@pytest.mark.parametrize("value", ["inf", "-inf", "nan"])
@pytest.mark.parametrize("key", [k for k, _ in FLOATS])
def test_every_float_of_the_schema_must_be_finite(default_cfg, key, value):
    """inf passes a check like τ₀ > 0; the run would then fail later (η₀ = inf·z, τ = inf) without
    naming the key. (test_cli.py gives algo.explore.tau0=inf on the command line.)"""
    cfg = default_cfg.copy()
    OmegaConf.update(cfg, key, float(value))
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}={value}: must be a finite number"):
        validate(cfg)


@pytest.mark.parametrize("overrides", [
    ["algo.explore.tau0=0.01"],  # below the default floor 0.05
    ["algo=reinforce_ob", "algo.explore.tau0=0.01"],  # σ₀ of the Gaussian policy
    ["algo.explore.tau_floor=0.5", "algo.explore.tau0=0.3"],
])
def test_tau0_below_its_floor_is_refused(overrides):
    """Training clamps τ to the floor after every update; a τ₀ below it would have the first
    iteration sample below the floor."""
    cfg = compose_cfg(*overrides)
    with pytest.raises(ConfigError, match=rf"^algo\.explore\.tau0={cfg.algo.explore.tau0}: below the floor algo\.explore\.tau_floor={cfg.algo.explore.tau_floor}"):
        validate(cfg)


def test_tau0_at_its_floor_is_accepted():
    validate(compose_cfg("algo.explore.tau0=0.05"))
    validate(compose_cfg("algo.explore.tau_floor=0.5", "algo.explore.tau0=0.5"))


def test_a_null_start_is_the_tasks():
    """algo.explore.tau0 / eta0_std null (the schema's default): the task's env.default_tau0 /
    default_eta0_std, as algo.optim.lr null is env.default_lr; a value given wins."""
    cfg = compose_cfg()
    assert cfg.algo.explore.tau0 is None and cfg.algo.explore.eta0_std is None
    assert explore_start(cfg) == (1.0, 1.0)  # the thesis' τ₀ = 1, η₀ ~ N(0, I) on its tasks
    gym = compose_cfg("env=gym")
    assert explore_start(gym) == (gym.env.default_tau0, gym.env.default_eta0_std) != (1.0, 1.0)
    assert explore_start(compose_cfg("env=gym", "algo.explore.tau0=0.7", "algo.explore.eta0_std=0.2")) == (0.7, 0.2)


def test_a_bad_task_start_is_refused_naming_the_env_key():
    with pytest.raises(ConfigError, match=r"^env\.default_tau0=0\.01: below the floor algo\.explore\.tau_floor=0\.05: set env\.default_tau0"):
        validate(compose_cfg("env.default_tau0=0.01"))
    with pytest.raises(ConfigError, match=r"^env\.default_tau0=-1\.0: must be > 0"):
        validate(compose_cfg("env.default_tau0=-1"))
    with pytest.raises(ConfigError, match=r"^env\.default_eta0_std=-1\.0: must be ≥ 0"):
        validate(compose_cfg("env.default_eta0_std=-1"))
    validate(compose_cfg("env.default_tau0=0.01", "algo.explore.tau0=0.5"))  # the algo's value is the one used
    for bad in ("0", "-0.5"):
        with pytest.raises(ConfigError, match=rf"^env\.tau0_action_fraction={float(bad)}: must be > 0 \(the perturbed action's spread"):
            validate(compose_cfg("env=gym", f"env.tau0_action_fraction={bad}"))
    validate(compose_cfg("env=gym", "env.tau0_action_fraction=null"))


def test_the_cap_of_tau_growth_below_the_floor_is_refused():
    with pytest.raises(ConfigError, match=r"^algo\.explore\.tau_max=0\.01: .* below the floor algo\.explore\.tau_floor=0\.05"):
        validate(compose_cfg("algo=iw_pgpe_ob_plus", "algo.explore.tau_max=0.01"))


def test_a_gym_env_without_gymnasium_names_the_extra(monkeypatch):
    """After a plain ``pip install -e .`` env=gym_pendulum failed inside torchrl's GymEnv."""
    cfg = compose_cfg("env=gym_pendulum")
    validate(cfg)
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "gymnasium" else real(name, *a))
    with pytest.raises(ConfigError, match=r"^env\.name='gym': needs Gymnasium, the optional extra: pip install 'pgpe_rl\[gym\]'"):
        validate(cfg)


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
        run = sweep / f"{s}_seed{s}"  # job s of the sweep seed=0,1
        assert (run / "checkpoints").is_dir() and (run / "learning_curve.png").exists(), sorted(os.listdir(sweep))
        assert f"seed: {s}" in (run / "config.yaml").read_text()


@pytest.mark.parametrize("overrides,message", [
    (["algo.update_rule=natural"], r"algo\.update_rule='natural': eNAC is a method of the Gaussian policy"),
    (["algo=tiw_enac", "algo.baseline=optimal"], r"algo\.baseline='optimal': eNAC takes no baseline"),
    (["algo=r3", "algo.self_normalize=true"], r"algo\.self_normalize=True: the EM update .* invariant to the scale"),
    (["algo=r3", "algo.iw_flatten=1.5"], r"algo\.iw_flatten=1\.5: must be in \[0, 1\]"),
    (["algo=rwr", "algo.reward_beta=0"], r"algo\.reward_beta=0\.0: must be > 0"),
    (["algo=tiw_enac", "algo.ridge=-1"], r"algo\.ridge=-1\.0: must be ≥ 0"),
    (["algo=rwr", "algo.truncation=2"], r"algo\.weighting='none': algo\.truncation"),
    (["algo=pgpe_ob", "algo.proposal=mixture"], r"algo\.proposal='mixture': needs algo\.weighting=importance"),
    (["algo=iw_reinforce_ob", "algo.proposal=mixture"], r"algo\.proposal='mixture': .* algo\.family=pgpe"),
    (["algo=r3", "algo.optim.updates_per_iteration=2"], r"algo\.optim\.updates_per_iteration=2: the EM update .* one update per iteration"),
    (["algo=iw_reinforce_ob", "algo.explore.growth=2"], r"algo\.explore\.growth=2\.0: .* PGPE family"),
    (["algo=reinforce_ob", "algo.optim.tau_max_change=0.2"], r"algo\.optim\.tau_max_change=0\.2: bounds τ of p\(θ\|ρ\): a PGPE option"),
    (["algo=iw_pgpe_ob_plus", "algo.natural=true"], r"algo\.natural=True: algo\.optim\.kind=trust_region"),
    (["algo=iw_pgpe_ob_plus", "algo.explore.growth=1"], r"algo\.explore\.growth=1\.0: must be > 1"),
    (["algo=iw_pgpe_ob_plus", "algo.optim.min_ess=0"], r"algo\.optim\.min_ess=0\.0: must be in \(0, 1\]"),
    (["algo=iw_pgpe_ob_plus", "algo.restart.patience=0"], r"algo\.restart\.patience=0: must be ≥ 1"),
    (["algo=reinforce_ob", "algo.restart.patience=5"], r"algo\.restart\.patience=5: restarts of τ are an option of the PGPE family"),
    (["algo=iw_pgpe_ob_plus", "algo.restart.patience=null", "algo.restart.keep_best=true"],
     r"algo\.restart\.fresh_eta=True: applies to restarts: set algo\.restart\.patience too"),
    (["algo=iw_pgpe_ob", "algo.restart.keep_best=true"], r"algo\.restart\.keep_best=True: applies to restarts"),
    (["algo=iw_pgpe_ob", "algo.restart.ties_are_progress=true"], r"algo\.restart\.ties_are_progress=True: applies to restarts"),
    (["algo=iw_pgpe_ob", "algo.restart.skip_late=true"], r"algo\.restart\.skip_late=True: applies to restarts"),
    (["algo=pgpe_ob", "algo.reuse_window=max_ess"], r"algo\.reuse_window='max_ess': .*algo\.weighting=none \(needs importance\)"),
    (["algo=iw_reinforce_ob", "algo.reuse_window=max_ess"], r"algo\.reuse_window='max_ess': .*algo\.family=reinforce \(needs pgpe\)"),
    (["algo=iw_pgpe_ob_plus", "algo.reuse_window=max_ess", "algo.baseline=optimal_per_coordinate"],
     r"algo\.reuse_window='max_ess': .*algo\.baseline=optimal_per_coordinate \(needs optimal or none\)"),
    (["algo=iw_pgpe_ob_plus", "algo.reuse_window=max_ess", "algo.proposal=mixture"],
     r"algo\.reuse_window='max_ess': .*algo\.proposal=mixture \(needs sampler\)"),
])
def test_comparator_options_are_validated_in_process(overrides, message):
    with pytest.raises(ConfigError, match=message):
        validate(compose_cfg(*overrides))


@pytest.mark.parametrize("algo", sorted(p.stem for p in (Path(__file__).parents[2] / "configs" / "algo").glob("*.yaml")))
def test_every_algo_name_is_one_plain_path_component(algo):
    """``algo.name`` is part of the run directory (``hydra.run.dir``); "IW-PGPE-OB+ (MIS)" made a
    directory a shell needs quoting for."""
    name = compose_cfg(f"algo={algo}").algo.name
    assert re.fullmatch(r"[A-Za-z0-9+_.-]+", name), name


@pytest.mark.parametrize("env,features", [("toy", "cartpole_kernels"), ("reach_2dof", "mountain_car_kernels"),
                                          ("mountain_car", "cartpole_kernels"), ("cartpole", "mountain_car_kernels")])
def test_kernel_features_of_another_task_are_refused_naming_the_key(env, features):
    """The kernels are laid out on their own task's state. Before session 43 toy/reach with another
    task's kernels stopped with a shape error after the run directory's files were written, and
    mountain car / cart-pole with each other's kernels trained on them without a word."""
    with pytest.raises(ConfigError, match=rf"env\.features={features!r}: are the kernels of env=\w+'s state; env={env} takes"):
        validate(compose_cfg(f"env={env}", f"env.features={features}"))


@pytest.mark.parametrize("env,features", [("cartpole", "cartpole_kernels"), ("mountain_car", "mountain_car_kernels"),
                                          ("mountain_car", "identity"), ("toy", "identity_bias")])
def test_a_tasks_own_kernels_and_the_identity_maps_validate(env, features):
    validate(compose_cfg(f"env={env}", f"env.features={features}"))


@pytest.mark.parametrize("overrides,key,owner", [
    (["env.id=Hopper-v5"], "env.id='Hopper-v5'", "env=gym"),  # env=gym forgotten: it trained mountain car
    (["env=toy", "env.max_episode_steps=5"], "env.max_episode_steps=5", "env=gym"),
    (["env=gym", "env.id=Pendulum-v1", "env.make=a:b"], "env.make='a:b'", "env=torchrl"),
    (["env=cartpole", "env.normalize_obs=true"], "env.normalize_obs=True", "env=gym and env=torchrl"),
])
def test_a_key_the_chosen_env_would_ignore_is_refused_naming_it(overrides, key, owner):
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: .*{re.escape(owner)}"):
        validate(compose_cfg(*overrides))


@pytest.mark.parametrize("algo, why", [("pgpe_ob", "its optimal baseline is that episode's own return"),
                                       ("reinforce_ob", "its optimal baseline is that episode's own return"),
                                       ("rwr", "the shift of its rewards by their minimum makes the one weight 0"),
                                       ("pgpe", None), ("iw_pgpe_ob", None), ("r3", None)])
def test_one_episode_per_iteration_is_refused_where_the_estimate_is_zero_every_iteration(algo, why):
    """episodes=1 with an on-policy method (algo.window=1) whose estimate from one episode is
    exactly zero ran without a word before session 44 and never moved (an outside probe:
    PGPE-OB, REINFORCE-OB and RWR on InvertedDoublePendulum-v5). The methods that learn from one
    episode (no baseline; reuse of earlier iterations) are accepted, and the refused ones are,
    with two."""
    from pgpe_rl.config import ConfigError, validate

    cfg = compose_cfg("env=toy", f"algo={algo}", "episodes=1")
    if why is None:
        validate(cfg)
    else:
        with pytest.raises(ConfigError, match=rf"^episodes=1: .* with one of them {why}"):
            validate(cfg)
        validate(compose_cfg("env=toy", f"algo={algo}", "episodes=2"))
