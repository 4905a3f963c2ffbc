"""Crash-safe file writes shared by the replay store and the checkpoints."""

from __future__ import annotations

import os
import tempfile
import time
from typing import Any

import torch

__all__ = ["atomic_torch_save"]

# Seconds to wait between writing the temporary file and replacing the target; set only by the
# tests that kill a run in the middle of a checkpoint write (never in normal use).
_FAULT_DELAY = float(os.environ.get("PGPE_RL_FAULT_SAVE_DELAY", "0") or 0)


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` to a temporary file in the target's directory, fsync, ``os.replace`` over the
    target, fsync the directory: a crash leaves the old file or the new one, never half of one."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        if _FAULT_DELAY:  # fault injection for the kill -9 tests: a window inside the write
            time.sleep(_FAULT_DELAY)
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
