"""A TorchRL env written the way ``env=torchrl`` wants one (README "Your own task"):

    pgpe-train env=torchrl env.make=pgpe_rl.envs.examples:point env.horizon=20

:class:`PointEnv` has E slots of a 1-D point, s ← s + a with a ∈ [−1, 1], reward −|s| per step; an
episode starts at s = ``start`` (3) and ends when |s| < 0.1. :func:`point` is its factory, with
the ``first_index`` that ``collector.workers=K`` needs (the slots are alike, so it is unused) and
a keyword ``env.kwargs`` can set (``+env.kwargs.start=1.5``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["PointEnv", "point"]


class PointEnv(EnvBase):
    """E slots of a 1-D point: s ← s + a, reward −|s|; an episode ends when |s| < 0.1."""

    def __init__(self, num_envs: int, start: float = 3.0) -> None:
        super().__init__(batch_size=torch.Size([num_envs]))
        self.start = float(start)
        self.observation_spec = Composite(observation=Unbounded((num_envs, 1), dtype=torch.float64), shape=(num_envs,))
        self.action_spec = Bounded(-1.0, 1.0, (num_envs, 1), dtype=torch.float64)
        self.reward_spec = Unbounded((num_envs, 1), dtype=torch.float64)
        self.s = torch.full((num_envs, 1), self.start, dtype=torch.float64)

    def _reset(self, td=None, **kwargs):  # a partial reset restarts the masked slots only
        mask = None if td is None else td.get("_reset", None)
        self.s[slice(None) if mask is None else mask.reshape(-1)] = self.start
        done = torch.zeros(self.batch_size[0], 1, dtype=torch.bool)
        return TensorDict({"observation": self.s.clone(), "done": done, "terminated": done.clone()}, self.batch_size)

    def _step(self, td):
        self.s = self.s + td["action"]
        done = self.s.abs() < 0.1
        return TensorDict(
            {"observation": self.s.clone(), "reward": -self.s.abs(), "done": done, "terminated": done.clone()},
            self.batch_size,
        )

    def _set_seed(self, seed):
        pass


def point(num_envs: int, first_index: int = 0, start: float = 3.0) -> PointEnv:
    """``env.make``'s factory of :class:`PointEnv`."""
    return PointEnv(num_envs, start=start)
