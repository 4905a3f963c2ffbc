"""TorchRL contracts of every task: specs, seeding, dtypes, batch sizes."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from pgpe_rl.envs import CartPoleSwingUpEnv, MountainCarEnv, ToyEnv

TASKS = [ToyEnv, CartPoleSwingUpEnv, MountainCarEnv]
RANDOM_TASKS = [ToyEnv, CartPoleSwingUpEnv]


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [1, 7])
def test_check_env_specs(task, dtype, n):
    env = task(n, dtype=dtype, seed=0)
    check_env_specs(env, seed=0)
    data = env.rollout(3, break_when_any_done=False)
    assert data.batch_size == (n, 3)
    for key in ["observation", ("next", "observation"), ("next", "reward"), "action"]:
        assert data[key].dtype == dtype


@pytest.mark.parametrize("task", TASKS)
def test_large_batch(task):
    env = task(100_000, seed=0)
    data = env.rollout(2, break_when_any_done=False)
    assert data.batch_size == (100_000, 2)
    assert torch.isfinite(data["next", "observation"]).all()


@pytest.mark.parametrize("task", RANDOM_TASKS)
def test_same_seed_bit_identical_different_seed_differs(task):
    def run(seed):
        env = task(5, seed=seed)
        torch.manual_seed(0)  # the random actions of rollout() come from the global RNG
        return env.rollout(6, break_when_any_done=False)

    a, b, c = run(1), run(1), run(2)
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["next", "observation"], c["next", "observation"])


@pytest.mark.parametrize("task", RANDOM_TASKS)
def test_set_seed_restarts_the_stream(task):
    env = task(5, seed=0)
    env.set_seed(9)
    first = env.reset()["observation"]
    env.set_seed(9)
    assert torch.equal(env.reset()["observation"], first)


def test_unseeded_envs_follow_torch_manual_seed():
    torch.manual_seed(4)
    a = ToyEnv(3).reset()["observation"]
    torch.manual_seed(4)
    assert torch.equal(ToyEnv(3).reset()["observation"], a)


def test_mountain_car_is_deterministic_whatever_the_seed():
    a = MountainCarEnv(3, seed=1).reset()["observation"]
    b = MountainCarEnv(3, seed=2).reset()["observation"]
    assert torch.equal(a, b)


@pytest.mark.parametrize("task", TASKS)
def test_partial_reset_keeps_the_other_episodes(task):
    env = task(4, seed=0)
    td = env.reset()
    td = env.rand_step(td)
    nxt = env.step_mdp(td) if hasattr(env, "step_mdp") else td["next"]
    nxt.set("_reset", torch.tensor([[True], [False], [True], [False]]))
    out = env.reset(nxt)
    assert torch.equal(out["observation"][1], nxt["observation"][1])
    assert torch.equal(out["observation"][3], nxt["observation"][3])
