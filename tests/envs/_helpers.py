"""Test helpers: a policy written independently of pgpe_rl.policies."""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict.nn import TensorDictModuleBase


class FnPolicy(TensorDictModuleBase):
    """Writes ``action = fn(observation, step)`` (step counts calls since construction)."""

    def __init__(self, fn: Callable[[torch.Tensor, int], torch.Tensor]) -> None:
        super().__init__()
        self.fn = fn
        self.step = 0
        self.in_keys = ["observation"]
        self.out_keys = ["action"]

    def forward(self, tensordict):
        tensordict.set("action", self.fn(tensordict.get("observation"), self.step))
        self.step += 1
        return tensordict
