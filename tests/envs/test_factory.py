"""``env.make``'s env factories (pgpe_rl.envs.factory): loading by name, the built env's checks,
each refusal naming the field and what to change."""

from __future__ import annotations

import pytest

from pgpe_rl.envs import EnvFactoryError, check_env_factory, load_env_factory, make_factory_env

from . import _factories

MOD = "tests.envs._factories"


def test_a_factory_is_found_by_module_colon_or_dot_name():
    assert load_env_factory(f"{MOD}:countdown") is _factories.countdown
    assert load_env_factory(f"{MOD}.countdown") is _factories.countdown


def test_a_module_beside_the_working_directory_is_found(tmp_path, monkeypatch):
    (tmp_path / "pgpe_rl_test_local_envs.py").write_text(
        "from tests.envs._factories import countdown as make\n", encoding="utf-8"
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("sys.path", [p for p in __import__("sys").path if p not in ("", str(tmp_path))])
    assert load_env_factory("pgpe_rl_test_local_envs:make") is _factories.countdown


def test_the_env_is_built_with_its_slot_offset():
    env = make_factory_env(f"{MOD}:countdown", 3, first_index=5)
    assert tuple(env.batch_size) == (3,) and env.index.tolist() == [5.0, 6.0, 7.0]
    env = make_factory_env(f"{MOD}:countdown_without_index", 2)
    assert tuple(env.batch_size) == (2,)
    check_env_factory(f"{MOD}:countdown", workers=2)


@pytest.mark.parametrize(
    ("path", "kwargs", "why"),
    [
        ("", {}, r"must name an env factory as 'module:function'"),
        ("countdown", {}, r"must name an env factory as 'module:function'"),
        ("no_such_module_xyz:make", {}, r"cannot import 'no_such_module_xyz' .*: start from the directory that holds it, "
                                        r"or add that directory to PYTHONPATH"),
        (f"{MOD}:no_such_function", {}, r"has no attribute 'no_such_function'"),
        (f"{MOD}:NOT_CALLABLE", {}, r"is a int, not a callable env factory"),
        (f"{MOD}:not_an_env", {}, r"returned a dict, not a TorchRL EnvBase"),
        (f"{MOD}:one_slot_short", {}, r"returned an env of batch \(2,\); it must be \[1\].*SerialEnv"),
        (f"{MOD}:discrete", {}, r"the env's action is torch\.int64 \(Categorical\).*need a floating action"),
        (f"{MOD}:renamed_observation", {}, r"no 'observation' entry \(it has \['state'\]\).*CatTensors"),
        (f"{MOD}:scalar_action", {}, r"the env's 'action' is a scalar per slot \(spec shape \(1,\) for batch \(1,\)\).*"
                                     r"UnsqueezeTransform\(-1, in_keys=\[\], in_keys_inv=\['action'\]\)"),
        (f"{MOD}:countdown_without_index", {"workers": 2}, r"takes no first_index, which collector\.workers=2 needs"),
        (f"{MOD}:raises", {}, r"make\(1\) raised RuntimeError: the licence server is unreachable \(an env factory is called as"),
        ("torchrl.envs:PendulumEnv", {}, r"make\(1\) raised TypeError"),
    ],
)
def test_a_bad_factory_is_refused_naming_the_field(path, kwargs, why):
    with pytest.raises(EnvFactoryError, match=why) as err:
        check_env_factory(path, field="env.make", **kwargs)
    assert str(err.value).startswith("env.make"), str(err.value)


def test_the_factorys_own_error_is_kept_as_the_cause():
    with pytest.raises(EnvFactoryError) as err:
        make_factory_env(f"{MOD}:raises", 4, first_index=0)
    assert isinstance(err.value.__cause__, RuntimeError) and "make(4)" in str(err.value)


def test_a_class_is_asked_for_first_index_by_its_init_not_by_torchrls_metaclass():
    """EnvBase's metaclass ``__call__(*args, **kwargs)`` takes any keyword; before, a class named as
    the factory (torchrl's PendulumEnv) was called with first_index= and failed in its __init__."""
    from pgpe_rl.envs.examples import PointEnv
    from pgpe_rl.envs.factory import takes_first_index
    from tests.collectors._gym_workers import CountdownEnv

    assert not takes_first_index(PointEnv) and takes_first_index(CountdownEnv)
    env = make_factory_env("pgpe_rl.envs.examples:PointEnv", 3)
    assert tuple(env.batch_size) == (3,)


def test_a_serial_env_factory_passes_the_check():
    """Before, the check's close() of a SerialEnv it never started raised "trying to close a closed
    environment" (and on a bad env, hid the error that named the fault)."""
    check_env_factory(f"{MOD}:serial")


def test_a_worker_share_of_a_factory_without_first_index_is_refused():
    with pytest.raises(EnvFactoryError, match=r"takes no first_index.*collector\.workers=1"):
        make_factory_env(f"{MOD}:countdown_without_index", 2, first_index=2)


def test_the_shipped_example_env_ends_early_at_its_optimum():
    """pgpe_rl.envs.examples:point (README): from s = 3, a = −1 reaches |s| < 0.1 at step 3,
    return −2 − 1 − 0 = −3 (the best there is); a = 0 never ends (the horizon)."""
    import torch

    from pgpe_rl.collectors import EpisodeCollector, episode_policy
    from pgpe_rl.envs import IdentityBiasFeatures

    check_env_factory("pgpe_rl.envs.examples:point", workers=2)
    env = make_factory_env("pgpe_rl.envs.examples:point", 2)
    policy = episode_policy(env, IdentityBiasFeatures(1), 2)
    theta = torch.tensor([[0.0, -1.0], [0.0, 0.0]], dtype=torch.float64)
    with EpisodeCollector(env, policy, horizon=20) as collector:
        records = collector.collect(theta, gamma=1.0).records
    assert records["length"].tolist() == [3, 20]
    assert records["return"].tolist() == [-3.0, -60.0]
