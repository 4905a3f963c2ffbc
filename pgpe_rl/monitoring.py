"""Run monitoring: a fixed tag vocabulary, written to TensorBoard and CSV exactly once per (tag, step).

The scalar history lives in memory and in every checkpoint. On resume the TensorBoard event
files and the CSV are rewritten from the checkpointed history before training continues, so a
run killed after logging iterations it had not yet checkpointed does not show them twice.

Videos (:data:`VIDEO_TAGS`, TensorBoard only) are animated GIFs, written to the event files as
``torch.utils.tensorboard``'s ``add_video`` writes them (a ``Summary.Image`` whose encoded image
is the GIF; TensorBoard's IMAGES tab plays it) without its moviepy, and kept beside them as
``<run>/videos/<name>/<step:06d>.gif`` for tag ``video/<name>``: on resume the videos up to the
checkpointed iteration are written to the new event files again and the later ones deleted.
"""

from __future__ import annotations

import csv
import glob
import os
import struct
from collections.abc import Mapping

import numpy as np
import torch

__all__ = ["TAGS", "VIDEO_TAGS", "RunLogger"]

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

#: Animations (``logger.video_every``): one episode of trial 0's mean policy, θ = η (PGPE) or
#: the mean action (REINFORCE), on a reach task (``pgpe_rl.trainers.video``).
VIDEO_TAGS = ("video/mean_policy",)


class RunLogger:
    """Writes scalars under :data:`TAGS` to TensorBoard (``<run>/tb``) and CSV (``<run>/scalars.csv``),
    and videos under :data:`VIDEO_TAGS` to TensorBoard (and ``<run>/videos``).

    Args:
        run_dir: the run directory.
        tensorboard, csv_file: which sinks to write.
        history: ``(tag, step, value)`` triples already logged (from a checkpoint): the sinks
            are rewritten from them, and the saved videos up to their last step. None: a new
            run (the videos of an earlier run in ``run_dir`` are deleted with its event files).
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
        if self._tb is not None:
            last = max((int(h[1]) for h in history), default=-1) if history else -1
            self._rewrite_videos(last)

    # -- videos ----------------------------------------------------------------------------
    def _video_path(self, tag: str, step: int) -> str:
        return os.path.join(self.run_dir, "videos", tag.removeprefix("video/"), f"{step:06d}.gif")

    def _rewrite_videos(self, last: int) -> None:
        """Write the saved videos of steps ≤ ``last`` to the (new) event files; delete the rest."""
        for tag in VIDEO_TAGS:
            folder = os.path.dirname(self._video_path(tag, 0))
            for path in sorted(glob.glob(os.path.join(folder, "*.gif*"))):
                name = os.path.basename(path)
                if name.endswith(".gif") and name[:-4].isdigit() and int(name[:-4]) <= last:
                    with open(path, "rb") as f:
                        self._write_gif(tag, f.read(), int(name[:-4]))
                else:  # a later step than the checkpoint's, or a write killed half-way (.gif.tmp)
                    os.unlink(path)

    def _write_gif(self, tag: str, gif: bytes, step: int) -> None:
        # torch.utils.tensorboard.summary.make_video's summary, with the GIF encoded here
        from tensorboard.compat.proto.summary_pb2 import Summary

        width, height = struct.unpack("<HH", gif[6:10])  # the GIF's logical screen size
        image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=gif)
        self._tb._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)

    def log_video(self, tag: str, frames: np.ndarray, step: int, fps: float = 10) -> None:
        """One animation (``frames`` ``[T, H, W, 3]`` uint8, played at ``fps``) at ``step``; a
        no-op without TensorBoard. The tag must be in :data:`VIDEO_TAGS`."""
        if tag not in VIDEO_TAGS:
            raise KeyError(f"unknown video tag {tag!r}; the vocabulary is pgpe_rl.monitoring.VIDEO_TAGS")
        if self._tb is None:
            return
        from pgpe_rl.envs.render import animation_bytes

        gif = animation_bytes(frames, fps)
        path = self._video_path(tag, int(step))
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path + ".tmp", "wb") as f:  # a kill mid-write leaves no truncated GIF to resume with
            f.write(gif)
        os.replace(path + ".tmp", path)
        self._write_gif(tag, gif, int(step))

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
