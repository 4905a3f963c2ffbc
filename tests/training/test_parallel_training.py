"""Training with parallel collection: the same seed gives the same ρ trajectory (every logged
scalar, bit for bit) whatever ``collector.workers``; a worker killed in the middle of a
collection is replaced, or the run stops with only whole iterations in its store and resumes to
the same bits."""

from __future__ import annotations

import threading

import pytest
import torch

from pgpe_rl.checkpoint import latest_checkpoint
from pgpe_rl.collectors import WorkerDiedError
from pgpe_rl.train import _Run, train
from tests.collectors import _workers as W
from tests.collectors._workers import descendants, describe, wait_for_no_descendants

from ._util import compose_cfg

# IW-PGPE-OB on mountain car: every iteration reuses all earlier records (the store matters)
MC = ["trials=2", "episodes=6", "iterations=4", "eval_episodes=4", "logger=none"]
# The toy draws noise inside its rollouts: two shards, whatever the number of workers.
TOY = ["env=toy", "trials=2", "episodes=6", "iterations=4", "eval_episodes=4", "logger=none", "collector.shards=2"]


def _history(run_dir):
    return latest_checkpoint(str(run_dir))["history"]


def _assert_same_run(a, b, dir_a, dir_b):
    for k in a.params:
        assert torch.equal(a.params[k], b.params[k]), k
    assert torch.equal(a.expected_return, b.expected_return)
    assert torch.equal(a.mean_policy_return, b.mean_policy_return)
    assert _history(dir_a) == _history(dir_b)  # every logged scalar of every iteration


@pytest.fixture(scope="module")
def mc_reference(tmp_path_factory):
    """collector.workers=1: the in-process path, as before parallel collection existed."""
    d = tmp_path_factory.mktemp("mc_reference")
    return train(compose_cfg(*MC), run_dir=str(d)), d


@pytest.fixture(scope="module")
def toy_reference(tmp_path_factory):
    """collector.workers=1 with two shards: both collected in this process, one after the other."""
    d = tmp_path_factory.mktemp("toy_reference")
    return train(compose_cfg(*TOY), run_dir=str(d)), d


def test_two_workers_give_the_rho_trajectory_of_one(mc_reference, tmp_path):
    """The mountain car draws nothing inside a rollout: the default shards (one per worker) do."""
    ref, ref_dir = mc_reference
    before = descendants()
    res = train(compose_cfg(*MC, "collector.workers=2"), run_dir=str(tmp_path / "w2"))
    _assert_same_run(ref, res, ref_dir, tmp_path / "w2")
    assert not (left := wait_for_no_descendants(before)), describe(left)  # the workers stop with the run


def _kill_mid_collection(iteration, monkeypatch, flag_dir, killed):
    """The workers' envs block in the training collection of ``iteration``; a thread SIGKILLs
    the first worker that blocked, then releases the other."""
    import pgpe_rl.train as training

    monkeypatch.setenv("PGPE_RL_TEST_FLAG_DIR", str(flag_dir))
    monkeypatch.setattr(training, "build_env", W.blocking_task_env)  # what the workers build
    original = _Run.collect

    def collect(self, it):
        if it != iteration or killed:
            return original(self, it)
        (flag_dir / "arm").touch()
        killer = threading.Thread(target=W.kill_first_blocked, args=(str(flag_dir), killed))
        killer.start()
        try:
            return original(self, it)
        finally:
            killer.join()

    monkeypatch.setattr(_Run, "collect", collect)


def test_a_worker_killed_mid_collection_is_replaced_and_the_run_keeps_its_bits(toy_reference, tmp_path, monkeypatch):
    ref, ref_dir = toy_reference
    killed: list[int] = []
    _kill_mid_collection(2, monkeypatch, tmp_path, killed)
    res = train(compose_cfg(*TOY, "collector.workers=2", "collector.retries=1"), run_dir=str(tmp_path / "run"))
    assert killed
    _assert_same_run(ref, res, ref_dir, tmp_path / "run")


def test_without_retries_the_run_stops_with_whole_iterations_only_and_resumes_bit_identical(toy_reference, tmp_path, monkeypatch):
    ref, ref_dir = toy_reference
    run_dir = tmp_path / "run"
    killed: list[int] = []
    _kill_mid_collection(2, monkeypatch, tmp_path, killed)
    with pytest.raises(WorkerDiedError, match=r"killed by SIGKILL.* while collecting 'train' of iteration 2; gave up after 0 retries"):
        train(compose_cfg(*TOY, "collector.workers=2", "collector.retries=0"), run_dir=str(run_dir))
    assert killed
    ckpt = latest_checkpoint(str(run_dir))
    assert ckpt["iteration"] == 2
    store = ckpt["store"]
    # iterations 0 and 1, every episode of each (trials · episodes = 12), nothing of iteration 2
    assert [it for it, _ in store["groups"]] == [0, 1]
    assert sorted(store["data"]["iteration"].flatten().tolist()) == [0] * 12 + [1] * 12
    monkeypatch.undo()
    res = train(compose_cfg(*TOY, f"resume={run_dir}"))
    _assert_same_run(ref, res, ref_dir, run_dir)


def test_a_gymnasium_run_leaves_no_process_behind(tmp_path):
    """torchrl's GymEnv keeps a vector env of one process per episode until closed; train() closes
    its envs (it did not: 16 processes outlived every such run)."""
    before = descendants()
    train(compose_cfg("env=gym_pendulum", "env.horizon=5", "trials=2", "episodes=4", "iterations=1", "eval_episodes=2",
                      "logger=none"), run_dir=str(tmp_path))
    assert not (left := wait_for_no_descendants(before)), describe(left)


def test_reinforce_on_a_stochastic_task_depends_on_the_shards_not_the_workers(tmp_path):
    """The toy draws noise and REINFORCE draws actions inside the rollout: fix collector.shards."""
    args = ["algo=iw_reinforce_ob", "env=toy", "trials=2", "episodes=4", "iterations=3", "eval_episodes=3", "logger=none", "collector.shards=2"]
    one = train(compose_cfg(*args), run_dir=str(tmp_path / "w1"))
    two = train(compose_cfg(*args, "collector.workers=2"), run_dir=str(tmp_path / "w2"))
    _assert_same_run(one, two, tmp_path / "w1", tmp_path / "w2")


def test_ray_actors_give_the_same_rho_trajectory(local_ray, mc_reference, tmp_path):
    ref, ref_dir = mc_reference
    res = train(compose_cfg(*MC, "collector=ray", "collector.workers=2"), run_dir=str(tmp_path / "ray"))
    _assert_same_run(ref, res, ref_dir, tmp_path / "ray")


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["collector.workers=0"], r"collector\.workers=0: must be ≥ 1"),
        (["collector.workers=3", "collector.shards=2"], r"collector\.shards=2: must be ≥ collector\.workers \(3\)"),
        (["collector.workers=13"], r"collector\.workers=13: more shards than episodes .*trials·episodes = 12"),
        (["collector.shards=9", "eval_episodes=4"], r"collector\.shards=9: more shards than episodes .*trials·eval_episodes = 8"),
        (["collector.retries=-1"], r"collector\.retries=-1: must be ≥ 0"),
        (["+collector.threads=2"], r"collector\.threads"),
    ],
)
def test_bad_collector_configs_name_the_key(overrides, message):
    """(collector.backend=slurm is refused by Hydra itself: tests/training/test_config.py, BAD_CHOICES.)"""
    from pgpe_rl.config import ConfigError, validate

    with pytest.raises(ConfigError, match=message):
        validate(compose_cfg("trials=2", "episodes=6", *overrides))


def test_the_ray_backend_without_ray_says_which_extra_to_install(monkeypatch):
    import importlib.util

    from pgpe_rl.config import ConfigError, validate

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    with pytest.raises(ConfigError, match=r"collector\.backend='ray': needs Ray.*pip install 'pgpe_rl\[ray\]'"):
        validate(compose_cfg("collector=ray"))
