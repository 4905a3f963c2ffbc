"""Batched TorchRL ``EnvBase`` tasks of the thesis and their feature maps (``docs/DESIGN.md``).

Batch = number of parallel episodes; observation ``"observation"`` is the raw state; action
``"action"``; fixed-length episodes (never done).

* toy system (§3.4.1), cart-pole swing-up (§3.4.2), mountain car (§4.3.2): pure torch;
* any Gymnasium task, in-process, one episode per slot (:func:`make_gym_env`, which may end
  early), and a running observation normaliser (:class:`ObservationNormalizer`);
* any TorchRL env from an importable factory (:func:`make_factory_env`, ``env=torchrl
  env.make=module:function``);
* upper-body humanoid reaching in MuJoCo (§4.3.3): ``HumanoidReachEnv`` with the tasks
  ``reach-2dof``, ``reach-4dof``, ``reach-9dof``; pictures of its episodes in
  :mod:`pgpe_rl.envs.render`. Imported on first use, so that ``import pgpe_rl.envs`` does not
  load MuJoCo.
"""

from __future__ import annotations

from pgpe_rl.envs.base import Actor, BatchedTaskEnv
from pgpe_rl.envs.cartpole import CartPoleSwingUpEnv, wrap_angle
from pgpe_rl.envs.features import (
    CartPoleKernels,
    IdentityBiasFeatures,
    IdentityFeatures,
    MountainCarKernels,
)
from pgpe_rl.envs.factory import EnvFactoryError, check_env_factory, load_env_factory, make_factory_env
from pgpe_rl.envs.gym import GymEpisodesEnv, GymSpaceError, check_gym_id, make_gym_env
from pgpe_rl.envs.normalizer import ObservationNormalizer, remap_linear_tau, remap_linear_theta, remap_records
from pgpe_rl.envs.mountain_car import VALLEY_BOTTOM, MountainCarEnv
from pgpe_rl.envs.toy import ToyEnv

_HUMANOID = ("JOINT_NAMES", "TASKS", "HumanoidReachEnv", "ReachTask", "SimulationUnstableError")

__all__ = [
    "Actor",
    "BatchedTaskEnv",
    "CartPoleKernels",
    "CartPoleSwingUpEnv",
    "EnvFactoryError",
    "GymEpisodesEnv",
    "GymSpaceError",
    "IdentityBiasFeatures",
    "IdentityFeatures",
    "MountainCarEnv",
    "MountainCarKernels",
    "ObservationNormalizer",
    "ToyEnv",
    "VALLEY_BOTTOM",
    "check_env_factory",
    "check_gym_id",
    "load_env_factory",
    "make_factory_env",
    "make_gym_env",
    "remap_linear_theta",
    "remap_linear_tau",
    "remap_records",
    "wrap_angle",
    *_HUMANOID,
]


def __getattr__(name: str):
    if name in _HUMANOID:
        from pgpe_rl.envs import humanoid

        return getattr(humanoid, name)
    raise AttributeError(f"module 'pgpe_rl.envs' has no attribute {name!r}")
