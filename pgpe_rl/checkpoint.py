"""Atomic, ``weights_only``-loadable checkpoints of a training run.

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts (no pickled objects):
the config as YAML text, ρ and the optimizer state, every RNG state as a tensor, the replay
store, the iteration and the logged history. Writes go to a temporary file in the same
directory, are fsync'ed, then ``os.replace``'d over the target (and the directory fsync'ed), so
a crash leaves either the old or the new file, never half of one.

Every checkpoint carries a SHA-256 digest of its content (``"checksum"``: every key, type,
dtype, shape and tensor byte, walked in a fixed order). A file whose content no longer matches
(a flipped byte in ρ's data, which ``torch.load`` itself does not notice) is refused with an
error naming the file, and :func:`latest_checkpoint` falls back to the previous checkpoint, as
for a truncated file.
"""

from __future__ import annotations

import hashlib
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
    "content_digest",
]

# 2: the content digest ("checksum") was added. Version 1 files (no digest) are still read.
FORMAT_VERSION = 2
_READS = (1, 2)
_NAME = re.compile(r"^ckpt_(\d{8})\.pt$")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: corrupt, truncated, or of another format version."""


def checkpoint_path(run_dir: str, iteration: int) -> str:
    return os.path.join(run_dir, "checkpoints", f"ckpt_{iteration:08d}.pt")


def save_checkpoint(run_dir: str, state: dict[str, Any], iteration: int, keep: int = 2) -> str:
    """Write ``state`` (plus format version and iteration) atomically; keep the newest ``keep``."""
    state = {"format_version": FORMAT_VERSION, "iteration": int(iteration), **state}
    state["checksum"] = content_digest(state)
    path = checkpoint_path(run_dir, iteration)
    atomic_torch_save(state, path)
    ckpts = _list(run_dir)
    for _, old in ckpts[:-keep]:
        os.unlink(old)
    return path


def content_digest(state: dict[str, Any]) -> str:
    """SHA-256 over the content of ``state`` except its ``"checksum"`` entry: keys in sorted order,
    the type of every value, and each tensor's dtype, shape and bytes. Two states with the same
    content give the same digest, whatever the file's zip layout."""
    h = hashlib.sha256()

    def walk(v: Any) -> None:
        if torch.is_tensor(v):
            t = v.detach().cpu()
            h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
            # a fresh stride-1 copy: expanded or size-1 tensors may have stride 0, which view refuses
            flat = torch.empty(t.numel(), dtype=t.dtype).copy_(t.reshape(-1))
            h.update(memoryview(flat.view(torch.uint8).numpy()))
        elif isinstance(v, dict):
            h.update(f"D{len(v)}".encode())
            for k in sorted(v, key=str):
                h.update(f"K{type(k).__name__}:{k}".encode())
                walk(v[k])
        elif isinstance(v, (list, tuple)):
            h.update(f"L{len(v)}".encode())
            for x in v:
                walk(x)
        elif isinstance(v, (str, int, float, bool)) or v is None:
            h.update(f"S{type(v).__name__}:{v!r}".encode())
        else:
            raise TypeError(f"checkpoint content of type {type(v).__name__} is not a tensor, number, string, list or dict")

    walk({k: v for k, v in state.items() if k != "checksum"})
    return "sha256:" + h.hexdigest()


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
        with open(path, "rb") as f:
            head = f.read(4)
        if head and head != b"PK\x03\x04":  # torch.save writes a zip archive; a truncated one still starts so
            raise CheckpointError(f"{path} is not a pgpe_rl checkpoint (not a file torch.save wrote; a run's "
                                  "checkpoints are <run>/checkpoints/ckpt_*.pt)") from err
        raise CheckpointError(f"corrupt or truncated checkpoint {path}: {type(err).__name__}: {err}") from err
    if not isinstance(state, dict) or "format_version" not in state:
        raise CheckpointError(f"{path} is not a pgpe_rl checkpoint")
    if state["format_version"] not in _READS:
        raise CheckpointError(
            f"{path} has checkpoint format version {state['format_version']}; this pgpe_rl reads version {FORMAT_VERSION}"
            f" (and the earlier {', '.join(str(v) for v in _READS if v != FORMAT_VERSION)})"
        )
    if state["format_version"] >= 2:
        stored = state.get("checksum")
        if stored is None:
            raise CheckpointError(f"corrupt checkpoint {path}: it has no checksum")
        actual = content_digest(state)
        if stored != actual:
            raise CheckpointError(f"corrupt checkpoint {path}: its content does not match its checksum "
                                  f"(stored {stored}, computed {actual})")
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
