"""Gymnasium tasks in process (pgpe_rl.envs.gym): specs and dtypes, one episode per slot (lazy
full resets, retired slots), seeds against gymnasium itself, clear errors naming ``env.id``, and
no process per episode."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

gym = pytest.importorskip("gymnasium", reason="Gymnasium is not installed (pip install 'pgpe_rl[gym]')")

from pgpe_rl.envs import GymEpisodesEnv, GymSpaceError, check_gym_id, make_gym_env  # noqa: E402
from tests.collectors._workers import descendants  # noqa: E402


class _TupleActionEnv(gym.Env):
    """A Gymnasium env whose action space is a Tuple of Boxes (not a Box)."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
    action_space = gym.spaces.Tuple((gym.spaces.Box(-1.0, 1.0, (1,)), gym.spaces.Box(-1.0, 1.0, (1,))))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2), {}

    def step(self, action):
        return np.zeros(2), 0.0, False, False, {}


class _IntBoxActionEnv(_TupleActionEnv):
    action_space = gym.spaces.Box(-3, 3, (1,), np.int64)


gym.register("PgpeTestTupleAction-v0", entry_point=_TupleActionEnv)
gym.register("PgpeTestIntBoxAction-v0", entry_point=_IntBoxActionEnv)


@pytest.mark.parametrize(
    ("env_id", "obs_dim", "k", "high"),
    [("Pendulum-v1", 3, 1, 2.0), ("InvertedPendulum-v5", 4, 1, 3.0), ("MountainCarContinuous-v0", 2, 1, 1.0), ("Hopper-v5", 11, 3, 1.0)],
)
def test_specs_dtypes_and_bounds(env_id, obs_dim, k, high):
    env = make_gym_env(env_id, 3, seed=0)
    try:
        assert env.batch_size == (3,)
        assert env.observation_spec["observation"].shape == (3, obs_dim)
        assert env.observation_spec["observation"].dtype == torch.float64  # cast to the policy's dtype
        assert env.reward_spec.dtype == torch.float64
        spec = env.action_spec
        assert spec.shape == (3, k) and spec.dtype == torch.float32  # the action space's own dtype
        assert torch.equal(spec.space.high, torch.full((3, k), high)) and torch.equal(spec.space.low, -spec.space.high)
        check_env_specs(env, seed=None)
    finally:
        env.close()
    with pytest.raises(ValueError, match="dtype must be a floating"):
        make_gym_env(env_id, 1, dtype=torch.int64)


def test_float32_policy_dtype():
    env = make_gym_env("Hopper-v5", 2, dtype=torch.float32, seed=0)
    td = env.reset()
    assert td["observation"].dtype == torch.float32
    env.close()


def test_first_episode_of_slot_i_is_gymnasium_reset_seed_plus_first_index_plus_i():
    env = make_gym_env("Hopper-v5", 3, seed=10, first_index=4)
    obs = env.reset()["observation"]
    assert torch.equal(env.reset()["observation"], obs)  # lazy: no step since the last reset
    assert env.resets == 1
    actions = np.stack([np.full(3, 0.1 * (i + 1), dtype=np.float32) for i in range(3)])
    td = env.step(TensorDict({"action": torch.from_numpy(actions)}, [3]))
    for i in range(3):
        ref = gym.make("Hopper-v5")
        want, _ = ref.reset(seed=10 + 4 + i)
        assert torch.equal(obs[i], torch.from_numpy(want))  # bit for bit, float64
        want_next, want_r, *_ = ref.step(actions[i])
        assert torch.equal(td["next", "observation"][i], torch.from_numpy(want_next))
        assert td["next", "reward"][i, 0].item() == want_r
    env.close()


def test_second_full_reset_continues_each_envs_rng():
    env = make_gym_env("InvertedPendulum-v5", 2, seed=3)
    env.reset()
    env.step(TensorDict({"action": torch.zeros(2, 1)}, [2]))
    second = env.reset()["observation"]
    assert env.resets == 2
    for i in range(2):
        ref = gym.make("InvertedPendulum-v5")
        ref.reset(seed=3 + i)
        want, _ = ref.reset()
        assert torch.equal(second[i], torch.from_numpy(want))
    env.close()


def test_a_done_slot_reset_partially_is_retired_not_restarted():
    """InvertedPendulum with a constant push falls within a few steps; the collector's partial
    reset of that slot retires it: no second episode, no more physics, reward 0, never done."""
    env = make_gym_env("InvertedPendulum-v5", 2, seed=0)
    td = env.reset()
    push = TensorDict({"action": torch.tensor([[3.0], [0.0]])}, [2])
    for _ in range(100):
        out = env.step(push)
        if out["next", "done"][0].item():
            break
    else:
        pytest.fail("a constant push of 3 did not end the episode in 100 steps")
    assert out["next", "terminated"][0].item() and not out["next", "done"][1].item()
    frozen = out["next", "observation"][0].clone()
    td = env.reset(TensorDict({"_reset": torch.tensor([[True], [False]]), "done": out["next", "done"],
                               "terminated": out["next", "terminated"], "truncated": out["next", "truncated"]}, [2]))
    assert env.active.tolist() == [False, True] and env.resets == 1
    assert torch.equal(td["observation"][0], frozen) and not td["done"].any()
    for _ in range(3):
        out = env.step(push)
        assert torch.equal(out["next", "observation"][0], frozen)
        assert out["next", "reward"][0].item() == 0.0 and not out["next", "done"][0].item()
    env.reset()  # a full reset starts a fresh episode in every slot
    assert env.active.tolist() == [True, True] and env.resets == 2
    env.close()


def test_bad_id_names_the_field_and_the_id():
    with pytest.raises(GymSpaceError, match=r"env\.id='NoSuchTask-v9' is not a Gymnasium id"):
        make_gym_env("NoSuchTask-v9", 2)
    with pytest.raises(GymSpaceError, match=r"env\.gym_id='Hoper-v5' is not a Gymnasium id"):
        check_gym_id("Hoper-v5", field="env.gym_id")
    with pytest.raises(GymSpaceError, match=r"env\.id must be a Gymnasium id"):
        make_gym_env("", 2)


def test_discrete_env_is_refused_naming_the_field():
    with pytest.raises(GymSpaceError, match=r"env\.id='CartPole-v1' has a discrete action space \(Discrete\(2\)\); "):
        make_gym_env("CartPole-v1", 2)
    with pytest.raises(GymSpaceError, match=r"env\.id='MountainCar-v0' has a discrete action space"):
        check_gym_id("MountainCar-v0")


def test_non_box_action_space_is_refused_naming_the_field():
    with pytest.raises(GymSpaceError, match=r"env\.id='PgpeTestTupleAction-v0' has a Tuple action space .*not a Box"):
        make_gym_env("PgpeTestTupleAction-v0", 1)
    with pytest.raises(GymSpaceError, match=r"env\.id='PgpeTestIntBoxAction-v0' has an integer Box action space"):
        make_gym_env("PgpeTestIntBoxAction-v0", 1)


def test_no_process_is_started():
    before = descendants()
    env = make_gym_env("Hopper-v5", 20, seed=0)
    env.rollout(5, break_when_any_done=False)
    assert not descendants() - before  # none started (one left by an earlier test may end meanwhile)
    env.close()


def test_is_an_envbase_with_one_process():
    assert issubclass(GymEpisodesEnv, __import__("torchrl").envs.EnvBase)


@pytest.mark.parametrize(("env_id", "mujoco_installed", "mujoco_hint"),
                         [("HalfCheetah-v5", False, True), ("HalfCheetah-v5", True, False), ("LunarLanderContinuous-v3", False, False)])
def test_a_missing_dependency_names_the_field_and_gives_the_mujoco_hint_only_for_a_mujoco_task(monkeypatch, env_id, mujoco_installed, mujoco_hint):
    """The hint to install gymnasium[mujoco] only where mujoco is missing: with it installed,
    Hopper-v2 (mujoco-py, moved to gymnasium-robotics) got it before session 44."""
    import importlib.util

    def make(*args, **kwargs):
        raise gym.error.DependencyNotInstalled("somepackage is not installed")

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(gym, "make", make)
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: (find_spec(name, *a) if mujoco_installed or name != "mujoco" else None))
    with pytest.raises(ModuleNotFoundError, match=rf"env.id='{env_id}' needs a package that is not installed") as info:
        make_gym_env(env_id, 1)
    assert ("gymnasium[mujoco]" in str(info.value)) is mujoco_hint


_LOCAL_ENV_MODULE = '''
import numpy as np, gymnasium as gym

class Walk(gym.Env):
    observation_space = gym.spaces.Box(-10.0, 10.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.s = np.array([2.0], np.float32)
        return self.s.copy(), {}

    def step(self, a):
        self.s = self.s + a
        return self.s.copy(), -float(abs(self.s[0])), bool(abs(self.s[0]) < 0.5), False, {}

gym.register("PgpeTestLocalWalk-v0", entry_point=Walk, max_episode_steps=5)
'''


def test_a_module_colon_id_registered_by_a_module_in_the_working_directory_is_found(tmp_path, monkeypatch):
    """Gymnasium's ``'module:Name-v0'`` ids import the module that registers the task; a console
    script's ``sys.path`` does not hold the working directory, so a user's module beside where
    ``pgpe-train`` runs was "a package that is not installed" before."""
    (tmp_path / "pgpe_rl_test_local_gym.py").write_text(_LOCAL_ENV_MODULE, encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr("sys.path", [p for p in __import__("sys").path if p not in ("", str(tmp_path))])
    check_gym_id("pgpe_rl_test_local_gym:PgpeTestLocalWalk-v0")
    env = make_gym_env("pgpe_rl_test_local_gym:PgpeTestLocalWalk-v0", 2, seed=0)
    td = env.reset()
    td["action"] = torch.tensor([[-1.0], [0.0]], dtype=torch.float32)
    out = env.step(td)["next"]
    assert out["reward"].flatten().tolist() == [-1.0, -2.0] and out["done"].flatten().tolist() == [False, False]
    env.close()


def test_a_module_colon_id_whose_module_is_missing_names_the_field_and_the_module(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(GymSpaceError, match=r"env\.id='pgpe_rl_no_such_module:Walk-v0': cannot import module "
                                             r"'pgpe_rl_no_such_module'") as err:
        make_gym_env("pgpe_rl_no_such_module:Walk-v0", 1)
    assert f"here {str(tmp_path)!r}" in str(err.value)  # the directory it looked in
