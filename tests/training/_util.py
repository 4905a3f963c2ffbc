"""Helpers for the training-system tests: compose the real Hydra configs, run the CLI, read TB."""

from __future__ import annotations

import glob
import os
import subprocess
import sys
from collections import Counter

import torch
from hydra import compose, initialize_config_module

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def compose_cfg(*overrides: str):
    """The packaged config with overrides, as Hydra's CLI would build it (without ``hydra:``)."""
    from pgpe_rl.config import register_configs

    register_configs()
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        return compose("config", overrides=list(overrides))


#: ``python -m pgpe_rl.train`` with SIGINT as a terminal gives it (KeyboardInterrupt). A process
#: started in the background of a non-interactive shell inherits SIGINT *ignored*, and so do the
#: pytest(-xdist) processes and the runs they start; Python then keeps ignoring it, and a Ctrl-C
#: test waits for ever (session 42: it passed or hung depending on whether its xdist worker had
#: run a Ray test first, which installs a SIGINT handler that exec resets to the default).
_WITH_TERMINAL_SIGINT = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
                         "sys.argv[0] = 'pgpe-train'; runpy.run_module('pgpe_rl.train', run_name='__main__', alter_sys=True)")


def cli(args: list[str], cwd: str, env: dict | None = None, terminal_sigint: bool = False, **kw) -> subprocess.Popen:
    """Start ``python -m pgpe_rl.train ARGS`` (the Hydra app of ``pgpe-train``); with
    ``terminal_sigint``, SIGINT raises KeyboardInterrupt in it whatever this process inherited."""
    full_env = {**os.environ, **(env or {})}
    start = ["-c", _WITH_TERMINAL_SIGINT] if terminal_sigint else ["-m", "pgpe_rl.train"]
    return subprocess.Popen(
        [sys.executable, *start, *args], cwd=cwd, env=full_env,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw,
    )


def tb_scalars(tb_dir: str) -> dict[tuple[str, int], list[float]]:
    """Every (tag, step) in the event files of ``tb_dir`` with all values written for it."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.util import tensor_util

    out: dict[tuple[str, int], list[float]] = {}
    for path in sorted(glob.glob(os.path.join(tb_dir, "events.out.tfevents.*"))):
        for ev in EventFileLoader(path).Load():
            for v in ev.summary.value:
                if v.tag.startswith("_hparams_") or v.HasField("image"):  # videos are GIF images
                    continue
                value = v.simple_value if v.HasField("simple_value") else float(tensor_util.make_ndarray(v.tensor))
                out.setdefault((v.tag, ev.step), []).append(value)
    return out


def tb_tag_counts(tb_dir: str) -> Counter:
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    c: Counter = Counter()
    for path in glob.glob(os.path.join(tb_dir, "events.out.tfevents.*")):
        for ev in EventFileLoader(path).Load():
            for v in ev.summary.value:
                c[v.tag] += 1
    return c


def same_state(a, b) -> bool:
    """Checkpoint contents equal bit for bit: tensors of the same dtype and shape (a NaN where the
    other has one, as in an unused baseline's buffer), dicts, lists and tuples of them, other values by ==."""
    if isinstance(a, torch.Tensor):
        if not (isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape):
            return False
        return bool(((a == b) | (a.isnan() & b.isnan())).all()) if a.is_floating_point() else torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same_state(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same_state(x, y) for x, y in zip(a, b))
    return a == b
