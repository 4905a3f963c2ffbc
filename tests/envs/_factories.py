"""Env factories of tests/envs/test_factory.py and the env=torchrl runs (imported by name, as
``env.make`` names them)."""

from __future__ import annotations

import torch
from torchrl.data import Categorical
from torchrl.envs import RenameTransform, SerialEnv, TransformedEnv

from tests.collectors._gym_workers import CountdownEnv

NOT_CALLABLE = 3


def countdown(num_envs: int, first_index: int = 0) -> CountdownEnv:
    return CountdownEnv(num_envs, first_index)


def countdown_without_index(num_envs: int) -> CountdownEnv:
    return CountdownEnv(num_envs)


def not_an_env(num_envs: int):
    return {"num_envs": num_envs}


def one_slot_short(num_envs: int) -> CountdownEnv:
    return CountdownEnv(num_envs + 1)


def discrete(num_envs: int) -> CountdownEnv:
    env = CountdownEnv(num_envs)
    env.action_spec = Categorical(3, (num_envs, 1), dtype=torch.int64)
    return env


def renamed_observation(num_envs: int):
    return TransformedEnv(CountdownEnv(num_envs), RenameTransform(in_keys=["observation"], out_keys=["state"]))


def raises(num_envs: int):
    raise RuntimeError("the licence server is unreachable")


def serial(num_envs: int):
    """Gymnasium's Pendulum-v1 one episode at a time (torchrl's GymEnv, batch []), batched by TorchRL's
    SerialEnv: the fix the batch error names, and a common way to write a factory."""
    from torchrl.envs import GymEnv

    return SerialEnv(num_envs, lambda: GymEnv("Pendulum-v1"))
