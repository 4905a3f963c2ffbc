"""pgpe_rl: policy gradients with parameter-based exploration, with importance-weighted sample
reuse and optimal baselines, on TorchRL.

Subpackages (see ``docs/DESIGN.md``): ``estimators`` (pure math), ``distributions`` (the
hyper-policy), ``objectives`` (TorchRL loss modules), ``envs``, ``policies``, ``collectors``,
``data``.
"""

from __future__ import annotations

import os as _os

# MuJoCo reads MUJOCO_GL once, when it is first imported, and torchrl imports it eagerly. On a
# machine without a display its default (GLFW) cannot render at all, so choose EGL offscreen
# rendering there before anything imports mujoco; an explicit MUJOCO_GL always wins.
if not _os.environ.get("DISPLAY"):
    _os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
__all__ = ["__version__"]
