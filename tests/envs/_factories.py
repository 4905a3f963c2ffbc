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


class PoisonedCountdownEnv(CountdownEnv):
    """The countdown env, but after its ``POISON_COLLECTION``-th full reset (the collector's reset at
    its construction is the 0th; each collection resets twice, once when it is seeded and once when
    it starts: iteration 1's collection is the 4th) slot ``POISON_SLOT`` of a 10-slot env pays NaN
    at step ``POISON_STEP`` (0-based): before it, the same frames as :func:`countdown`."""

    def __init__(self, num_envs: int, first_index: int = 0) -> None:
        super().__init__(num_envs, first_index)
        self.collections = -1

    def _reset(self, tensordict=None, **kwargs):
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None or bool(mask.all()):
            self.collections += 1
        return super()._reset(tensordict, **kwargs)

    def _step(self, tensordict):
        out = super()._step(tensordict)
        if self.batch_size[0] == 10 and self.collections == POISON_COLLECTION and int(self.t[POISON_SLOT]) == POISON_STEP + 1:
            out.get("reward")[POISON_SLOT] = float("nan")
        return out


POISON_COLLECTION, POISON_SLOT, POISON_STEP = 4, 3, 2


def poisoned_countdown(num_envs: int, first_index: int = 0) -> CountdownEnv:
    return PoisonedCountdownEnv(num_envs, first_index)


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


def unbounded_action(num_envs: int, first_index: int = 0) -> CountdownEnv:
    """The countdown env with TorchRL's ``Unbounded`` action spec (its space reports ±finfo.max)."""
    from torchrl.data import Unbounded

    env = CountdownEnv(num_envs, first_index)
    env.action_spec = Unbounded((num_envs, 1), dtype=torch.float32)
    return env


def huge_box_action(num_envs: int, first_index: int = 0) -> CountdownEnv:
    """The countdown env with two actions: one in [−10, 10], one in ±finfo(float32).max, Gymnasium's
    idiom for an unbounded Box."""
    from torchrl.data import Bounded

    env = CountdownEnv(num_envs, first_index)
    big = torch.finfo(torch.float32).max
    low = torch.tensor([-10.0, -big]).expand(num_envs, 2).clone()
    env.action_spec = Bounded(low, -low, (num_envs, 2), dtype=torch.float32)
    return env


def scalar_action(num_envs: int, first_index: int = 0) -> CountdownEnv:
    """The countdown env with one scalar action per slot: its spec is ``[num_envs]``, no action dim."""
    from torchrl.data import Bounded

    env = CountdownEnv(num_envs, first_index)
    env.action_spec = Bounded(-10.0, 10.0, (num_envs,), dtype=torch.float32)
    return env


def scalar_action_unsqueezed(num_envs: int, first_index: int = 0):
    """:func:`scalar_action` with the fix its error names, pasted as it stands."""
    from torchrl.envs import UnsqueezeTransform

    return TransformedEnv(scalar_action(num_envs, first_index), UnsqueezeTransform(-1, in_keys=[], in_keys_inv=['action']))
