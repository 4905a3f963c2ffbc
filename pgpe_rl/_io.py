"""Crash-safe file writes shared by the replay store and the checkpoints."""

from __future__ import annotations

import os
import tempfile
import time
from typing import Any

import torch

__all__ = ["atomic_torch_save"]

# Fault injection for the tests that kill a run at a chosen point (never set in normal use):
# PGPE_RL_FAULT_PAUSE="<file name>:<before|inside>" makes the write of that file (e.g.
# ckpt_00000004.pt) stop before it starts or after the temporary file is written and fsync'ed,
# but before os.replace; it then creates "<target>.paused-<where>" and waits (600 s at most) to be
# killed. The test waits for that file, not for a time: the kill lands at the same point whatever
# the machine's load.
_FAULT_PAUSE = os.environ.get("PGPE_RL_FAULT_PAUSE", "")


def _fault_pause(path: str, where: str) -> None:
    name, _, at = _FAULT_PAUSE.rpartition(":")
    if name != os.path.basename(path) or at != where:
        return
    with open(f"{path}.paused-{where}", "w"):
        pass
    deadline = time.monotonic() + 600.0  # never hang for good
    while time.monotonic() < deadline:
        time.sleep(0.05)


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` to a temporary file in the target's directory, fsync, ``os.replace`` over the
    target, fsync the directory: a crash leaves the old file or the new one, never half of one."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    if _FAULT_PAUSE:
        _fault_pause(path, "before")
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        if _FAULT_PAUSE:
            _fault_pause(path, "inside")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:
        dir_fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
