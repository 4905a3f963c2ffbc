"""Env factories of the TorchRL-collector tests (workers import this module by name): a generic
``EnvBase`` whose slots end at known steps and that the collector auto-resets into a second
episode, and Gymnasium tasks."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from pgpe_rl.envs import make_gym_env

SECOND_EPISODE_BONUS = 1000.0


def countdown_length(index: int) -> int:
    """Episode index e ends after L = 3 + e mod 5 steps."""
    return 3 + index % 5


class CountdownEnv(EnvBase):
    """Slot j (episode e = first_index + j): observation (t, e) in float32, reward = the action
    received (a float32 in [−10, 10]), done after L(e) steps. A partial reset restarts the slot
    (like any TorchRL env) and its later episodes earn SECOND_EPISODE_BONUS more per step, so a
    frame of a second episode that leaked into a record shows."""

    _has_frame_skip = False

    def __init__(self, num_envs: int, first_index: int = 0) -> None:
        super().__init__(batch_size=torch.Size([num_envs]))
        n = num_envs
        self.observation_spec = Composite(observation=Unbounded((n, 2), dtype=torch.float32), shape=(n,))
        self.action_spec = Bounded(-10.0, 10.0, (n, 1), dtype=torch.float32)
        self.reward_spec = Unbounded((n, 1), dtype=torch.float32)
        self.full_done_spec = Composite(
            done=Categorical(2, (n, 1), dtype=torch.bool),
            terminated=Categorical(2, (n, 1), dtype=torch.bool),
            truncated=Categorical(2, (n, 1), dtype=torch.bool),
            shape=(n,),
        )
        index = torch.arange(first_index, first_index + n)
        self.index = index.to(torch.float32)
        self.length = torch.tensor([countdown_length(int(e)) for e in index])
        self.t = torch.zeros(n, dtype=torch.int64)
        self.episode = torch.zeros(n, dtype=torch.int64)
        self.steps = 0  # batched steps taken

    def _obs(self):
        return torch.stack([self.t.to(torch.float32), self.index], -1)

    def _reset(self, tensordict=None, **kwargs):
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            self.t.zero_()
            self.episode.zero_()
        else:
            m = mask.reshape(-1)
            self.t[m] = 0
            self.episode[m] += 1
        false = torch.zeros(self.batch_size[0], 1, dtype=torch.bool)
        return TensorDict({"observation": self._obs(), "done": false, "terminated": false.clone(), "truncated": false.clone()}, self.batch_size)

    def _step(self, tensordict):
        action = tensordict.get("action").reshape(-1)
        self.steps += 1
        reward = action + SECOND_EPISODE_BONUS * (self.episode > 0).to(torch.float32)
        self.t += 1
        done = (self.t >= self.length).unsqueeze(-1)
        return TensorDict(
            {"observation": self._obs(), "reward": reward.unsqueeze(-1), "done": done, "terminated": done.clone(),
             "truncated": torch.zeros_like(done)},
            self.batch_size,
        )

    def _set_seed(self, seed):
        pass


def countdown(num_envs: int, first_index: int = 0) -> CountdownEnv:
    return CountdownEnv(num_envs, first_index)


def inverted_pendulum(num_envs: int, first_index: int = 0):
    return make_gym_env("InvertedPendulum-v5", num_envs, seed=0, first_index=first_index)


def serial_pendulum(num_envs: int, first_index: int = 0):
    """Pendulum-v1 one episode at a time (torchrl's GymEnv), batched by TorchRL's SerialEnv, under
    a transform: the factory the docs suggest for such an env. ``first_index`` is taken and not
    used: the collector seeds slot j with seed + first_index + j."""
    from torchrl.envs import GymEnv, SerialEnv, StepCounter, TransformedEnv

    return TransformedEnv(SerialEnv(num_envs, lambda: GymEnv("Pendulum-v1")), StepCounter(1000))
