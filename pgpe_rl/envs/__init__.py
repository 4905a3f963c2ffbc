"""Batched TorchRL environments of the thesis' tasks.

``humanoid``: upper-body humanoid reaching in MuJoCo (§4.3.3): ``HumanoidReachEnv`` with the
tasks ``reach-2dof``, ``reach-4dof``, ``reach-9dof``. Pictures of its episodes: ``render``.
"""

from __future__ import annotations

from pgpe_rl.envs.humanoid import (
    JOINT_NAMES,
    TASKS,
    HumanoidReachEnv,
    ReachTask,
    SimulationUnstableError,
)

__all__ = ["JOINT_NAMES", "TASKS", "HumanoidReachEnv", "ReachTask", "SimulationUnstableError"]
