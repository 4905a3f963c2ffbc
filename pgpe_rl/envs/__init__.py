"""Batched TorchRL ``EnvBase`` tasks of the thesis and their feature maps (``docs/DESIGN.md``).

Batch = number of parallel episodes; observation ``"observation"`` is the raw state; action
``"action"``; fixed-length episodes (never done).
"""

from __future__ import annotations

from pgpe_rl.envs.base import Actor, BatchedTaskEnv
from pgpe_rl.envs.cartpole import CartPoleSwingUpEnv, wrap_angle
from pgpe_rl.envs.features import CartPoleKernels, IdentityFeatures, MountainCarKernels
from pgpe_rl.envs.mountain_car import VALLEY_BOTTOM, MountainCarEnv
from pgpe_rl.envs.toy import ToyEnv

__all__ = [
    "Actor",
    "BatchedTaskEnv",
    "CartPoleKernels",
    "CartPoleSwingUpEnv",
    "IdentityFeatures",
    "MountainCarEnv",
    "MountainCarKernels",
    "ToyEnv",
    "VALLEY_BOTTOM",
    "wrap_angle",
]
