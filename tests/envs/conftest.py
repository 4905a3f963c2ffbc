"""Offscreen rendering: MuJoCo reads MUJOCO_GL once, when it is first imported, which a test
module may do before ``pgpe_rl.envs.humanoid`` can choose EGL; choose it here, before any."""

from __future__ import annotations

import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")
