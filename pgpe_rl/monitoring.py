"""Run monitoring: a fixed tag vocabulary, written to TensorBoard and CSV exactly once per (tag, step).

The scalar history lives in memory and in every checkpoint. On resume the TensorBoard event
files and the CSV are rewritten from the checkpointed history before training continues, so a
run killed after logging iterations it had not yet checkpointed does not show them twice.
"""

from __future__ import annotations

import csv
import glob
import os
from collections.abc import Mapping

import torch

__all__ = ["TAGS", "RunLogger"]

#: The tag vocabulary. ``train/`` is about the episodes collected for learning, ``eval/`` about
#: fresh test episodes (never used for learning), ``diag/`` about the estimator and the update.
TAGS = (
    "train/return_mean",
    "train/return_max",
    "train/episodes",
    "train/episode_length",  # env.name=gym: mean steps before the episodes ended
    "eval/expected_return",
    "eval/mean_policy_return",
    "diag/eta_mean",
    "diag/eta_norm",
    "diag/tau_mean",
    "diag/tau_min",
    "diag/tau_clamped",
    "diag/baseline",
    "diag/ess",
    "diag/max_weight",
    "diag/max_log_weight",
    "diag/frac_truncated",
    "diag/grad_norm",
    "diag/n_records",
    "diag/restarts",
    "diag/normalizer_shift",  # env.normalize_obs: the largest move of a trial's observation map
)


class RunLogger:
    """Writes scalars under :data:`TAGS` to TensorBoard (``<run>/tb``) and CSV (``<run>/scalars.csv``).

    Args:
        run_dir: the run directory.
        tensorboard, csv_file: which sinks to write.
        history: ``(tag, step, value)`` triples already logged (from a checkpoint): the sinks
            are rewritten from them.
    """

    def __init__(self, run_dir: str, tensorboard: bool = True, csv_file: bool = True, history: list | None = None):
        self.run_dir = run_dir
        self.history: list[tuple[str, int, float]] = []
        self._tb = None
        self._csv_path = os.path.join(run_dir, "scalars.csv") if csv_file else None
        self._tb_dir = os.path.join(run_dir, "tb") if tensorboard else None
        if self._tb_dir is not None:
            for old in glob.glob(os.path.join(self._tb_dir, "events.out.tfevents.*")):
                os.unlink(old)
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(log_dir=self._tb_dir)
        if self._csv_path is not None:
            with open(self._csv_path, "w", newline="") as f:
                csv.writer(f).writerow(["tag", "step", "value"])
        for tag, step, value in history or []:
            self._write(tag, int(step), float(value))

    def _write(self, tag: str, step: int, value: float) -> None:
        self.history.append((tag, step, value))
        if self._tb is not None:
            self._tb.add_scalar(tag, value, global_step=step)
        if self._csv_path is not None:
            with open(self._csv_path, "a", newline="") as f:
                csv.writer(f).writerow([tag, step, repr(value)])

    def log(self, scalars: Mapping[str, float | torch.Tensor], step: int) -> None:
        """Log one step; every tag must be in :data:`TAGS`."""
        for tag, value in scalars.items():
            if tag not in TAGS:
                raise KeyError(f"unknown tag {tag!r}; the vocabulary is pgpe_rl.logging.TAGS")
            self._write(tag, step, float(value))

    def log_hparams(self, flat: Mapping[str, object]) -> None:
        """Hyper-parameters, once per run (TensorBoard's HPARAMS tab and ``hparams.txt``)."""
        if self._tb is not None:
            from torch.utils.tensorboard.summary import hparams

            clean = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in flat.items()}
            for ev in hparams(clean, {})[:3]:
                self._tb.file_writer.add_summary(ev)

    def flush(self) -> None:
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        if self._tb is not None:
            self._tb.flush()
            self._tb.close()
            self._tb = None
