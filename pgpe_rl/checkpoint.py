"""Atomic, ``weights_only``-loadable checkpoints of a training run.

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts (no pickled objects):
the config as YAML text, ρ and the optimizer state, every RNG state as a tensor, the replay
store, the iteration and the logged history. Writes go to a temporary file in the same
directory, are fsync'ed, then ``os.replace``'d over the target (and the directory fsync'ed), so
a crash leaves either the old or the new file, never half of one.
"""

from __future__ import annotations

import os
import re
import warnings
from typing import Any

import torch

from pgpe_rl._io import atomic_torch_save

__all__ = [
    "FORMAT_VERSION",
    "CheckpointError",
    "atomic_torch_save",
    "save_checkpoint",
    "load_checkpoint",
    "latest_checkpoint",
    "checkpoint_path",
]

FORMAT_VERSION = 1
_NAME = re.compile(r"^ckpt_(\d{8})\.pt$")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: corrupt, truncated, or of another format version."""


def checkpoint_path(run_dir: str, iteration: int) -> str:
    return os.path.join(run_dir, "checkpoints", f"ckpt_{iteration:08d}.pt")


def save_checkpoint(run_dir: str, state: dict[str, Any], iteration: int, keep: int = 2) -> str:
    """Write ``state`` (plus format version and iteration) atomically; keep the newest ``keep``."""
    state = {"format_version": FORMAT_VERSION, "iteration": int(iteration), **state}
    path = checkpoint_path(run_dir, iteration)
    atomic_torch_save(state, path)
    ckpts = _list(run_dir)
    for _, old in ckpts[:-keep]:
        os.unlink(old)
    return path


def _list(run_dir: str) -> list[tuple[int, str]]:
    d = os.path.join(run_dir, "checkpoints")
    if not os.path.isdir(d):
        return []
    out = [(int(m.group(1)), os.path.join(d, n)) for n in os.listdir(d) if (m := _NAME.match(n))]
    return sorted(out)


def load_checkpoint(path: str) -> dict[str, Any]:
    """Load with ``weights_only=True``; a truncated/corrupt file or another format version raises
    :class:`CheckpointError` naming the file."""
    try:
        with open(path, "rb") as f:
            state = torch.load(f, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises RuntimeError / UnpicklingError / EOFError variants
        raise CheckpointError(f"corrupt or truncated checkpoint {path}: {type(err).__name__}: {err}") from err
    if not isinstance(state, dict) or "format_version" not in state:
        raise CheckpointError(f"{path} is not a pgpe_rl checkpoint")
    if state["format_version"] != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format version {state['format_version']}; this pgpe_rl reads version {FORMAT_VERSION}"
        )
    return state


def latest_checkpoint(run_dir: str) -> dict[str, Any] | None:
    """The newest checkpoint of ``run_dir`` that loads; older ones are tried when the newest is
    corrupt (with a warning). ``None`` when there is none."""
    errors = []
    for _, path in reversed(_list(run_dir)):
        try:
            return load_checkpoint(path)
        except CheckpointError as err:
            if "format version" in str(err):
                raise
            errors.append(str(err))
            warnings.warn(f"skipping unusable checkpoint: {err}", RuntimeWarning, stacklevel=2)
    if errors:
        raise CheckpointError("no usable checkpoint in " + run_dir + ":\n" + "\n".join(errors))
    return None
