"""Pictures of reaching episodes: frames, filmstrips (Figs 4.11, 4.13, 4.15), traces (Fig 4.10).

Offscreen rendering needs an OpenGL backend chosen before ``mujoco`` is first imported:
``MUJOCO_GL=egl`` (``import pgpe_rl`` sets it by default on a machine without a display).

Typical use, from a rollout ``td = env.rollout(100, policy)`` of a :class:`HumanoidReachEnv`::

    qpos = episode_qpos(env, td, episode=0)                  # [T + 1, nq], from the observations
    frames = render_frames(env.model, qpos)                  # [T + 1, H, W, 3] uint8
    save_frames(frames, "frames/")                           # frame_000.png, ...
    save_filmstrip("strip.png", frames, steps=[0, 2, 4, 6, 10, 20])
    save_animation(frames, "reach.gif", fps=20)                # real time: one frame per 50 ms step
    fig = plot_traces({"learned": trajectory_traces(td, episode=0)})
    fig.savefig("traces.png")

The committed ``docs/figures/reach2dof_filmstrip.png`` is made by ``scripts/make_filmstrip.py``.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase

from pgpe_rl.envs.humanoid import HumanoidReachEnv

__all__ = [
    "RenderError",
    "animation_bytes",
    "episode_qpos",
    "plot_traces",
    "render_frames",
    "save_animation",
    "save_filmstrip",
    "save_frames",
    "filmstrip",
    "trajectory_traces",
]


class RenderError(RuntimeError):
    """Offscreen rendering is not available (no OpenGL backend): what to set is in the message."""


def episode_qpos(env: HumanoidReachEnv, rollout: TensorDictBase, episode: int = 0) -> np.ndarray:
    """Joint angles ``[T + 1, nq]`` of one episode of a rollout ``[N, T]``, initial state first."""
    obs = rollout.get("observation")[episode]
    last = rollout.get(("next", "observation"))[episode, -1:]
    return env.qpos_from_observation(torch.cat([obs, last], dim=0))


def render_frames(
    model: mujoco.MjModel,
    qpos: np.ndarray,
    *,
    width: int = 320,
    height: int = 240,
    camera: str = "side",
) -> np.ndarray:
    """Render one RGB frame per row of ``qpos`` (``[T, nq]``) → ``[T, height, width, 3]`` uint8.

    ``camera``: a camera of the model, ``"side"`` (from the right, for 2-DoF) or ``"front"``.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos: expected shape [T, {model.nq}], got {list(qpos.shape)}")
    data = mujoco.MjData(model)
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    except Exception as err:  # the message of a missing GL backend does not say what to do
        raise RenderError(
            "offscreen rendering failed; set MUJOCO_GL=egl in the environment before mujoco is "
            f"imported (e.g. `MUJOCO_GL=egl python ...`): {err}"
        ) from err
    frames = np.empty((len(qpos), height, width, 3), dtype=np.uint8)
    try:
        for t, q in enumerate(qpos):
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            frames[t] = renderer.render()
    finally:
        renderer.close()
    return frames


def save_frames(frames: np.ndarray, directory: str | Path, prefix: str = "frame") -> list[Path]:
    """Write each frame as ``<directory>/<prefix>_<t:03d>.png``; returns the paths."""
    import matplotlib.image

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for t, frame in enumerate(frames):
        path = directory / f"{prefix}_{t:03d}.png"
        matplotlib.image.imsave(path, frame)
        paths.append(path)
    return paths


def filmstrip(frames: np.ndarray, steps: Sequence[int], gap: int = 4) -> np.ndarray:
    """The frames at ``steps`` side by side, separated by ``gap`` white columns → ``[H, W', 3]``."""
    frames = np.asarray(frames)
    if not steps:
        raise ValueError("steps: expected at least one step")
    bad = [s for s in steps if not 0 <= s < len(frames)]
    if bad:
        raise ValueError(f"steps: {bad} outside the episode's {len(frames)} frames")
    h, _, c = frames.shape[1:]
    white = np.full((h, gap, c), 255, dtype=frames.dtype)
    parts = []
    for i, s in enumerate(steps):
        if i:
            parts.append(white)
        parts.append(frames[s])
    return np.concatenate(parts, axis=1)


def save_filmstrip(
    path: str | Path, frames: np.ndarray, steps: Sequence[int], title: str | None = None
) -> Path:
    """Save the frames at ``steps`` as one labelled PNG (each panel titled with its time step)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    frames = np.asarray(frames)
    filmstrip(frames, steps)  # validates steps
    h, w = frames.shape[1:3]
    dpi = 100
    fig = Figure(figsize=(len(steps) * w / dpi, (h + 40 + (30 if title else 0)) / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    top = 1 - (30 / (h + 70) if title else 0)
    axes = fig.subplots(1, len(steps), squeeze=False)[0]
    fig.subplots_adjust(left=0, right=1, bottom=0, top=top - 40 / (h + 70 + 30), wspace=0.02)
    for ax, s in zip(axes, steps):
        ax.imshow(frames[s])
        ax.set_title(f"t = {s}", fontsize=10)
        ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=11)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


#: The fastest frame rate a GIF animation is written at: GIF delays are whole centiseconds, and
#: viewers (browsers, TensorBoard's) show delays below 2 cs as 10 cs.
MAX_GIF_FPS = 50


def _check_frames(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.dtype != np.uint8:
        raise TypeError(f"frames: expected dtype uint8 (as render_frames returns), got {frames.dtype}")
    if frames.ndim != 4 or frames.shape[-1] != 3 or 0 in frames.shape:
        raise ValueError(f"frames: expected shape [T, H, W, 3] with T, H, W >= 1, got {list(frames.shape)}")
    return frames


def _check_int(name: str, value: object, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low or (high is not None and value > high):
        span = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name}: expected an integer {span}, got {value!r}")
    return int(value)


def _gif_delays_ms(n: int, fps: float) -> list[int]:
    """Frame i starts at round(100 i / fps) centiseconds: each delay is within 1 cs of 100/fps and
    their sum (the animation's length) within 1 cs of n / fps. In ms, whole centiseconds."""
    starts = [round(100 * i / fps) for i in range(n + 1)]
    return [10 * (b - a) for a, b in zip(starts, starts[1:])]


def animation_bytes(
    frames: np.ndarray,
    fps: float = 20,
    *,
    every: int = 1,
    size: tuple[int, int] | None = None,
    colors: int = 128,
) -> bytes:
    """An animated, looping GIF of ``frames``, as bytes (a file's content; TensorBoard's image).

    Args:
        frames: RGB frames ``[T, H, W, 3]`` uint8, as :func:`render_frames` returns.
        fps: frames per second as played, of the frames kept; in (0, :data:`MAX_GIF_FPS`]. The
            reach tasks' control period is 50 ms: ``fps = 20 / every`` plays an episode in real
            time.
        every: keep every ``every``-th frame, ``frames[::every]`` (the first is always kept).
        size: ``(width, height)`` to resize the frames to (Lanczos), or None to keep theirs.
        colors: the palette's size, in [2, 256]: one palette for all frames, chosen by Pillow's
            maximum-coverage quantiser over up to 16 of them (median cut drops a small, bright
            object such as the red target), no dithering (flat colours compress).

    Returns:
        The GIF's bytes. Frame delays are whole centiseconds (:func:`_gif_delays_ms`). Pillow
        writes a run of identical consecutive frames (after quantisation; a pose that is held)
        as one frame with their summed delay: the animation is the same, with fewer frames.
    """
    from PIL import Image

    frames = _check_frames(frames)
    if isinstance(fps, bool) or not isinstance(fps, (int, float, np.number)) or not (0 < fps <= MAX_GIF_FPS):
        raise ValueError(f"fps: expected a number in (0, {MAX_GIF_FPS}], got {fps!r}")
    every = _check_int("every", every, 1)
    colors = _check_int("colors", colors, 2, 256)
    if size is not None:
        if len(size) != 2:
            raise ValueError(f"size: expected (width, height), got {size!r}")
        size = (_check_int("size[0] (width)", size[0], 1), _check_int("size[1] (height)", size[1], 1))
    images = [Image.fromarray(f) for f in frames[::every]]
    if size is not None and size != images[0].size:
        images = [im.resize(size, Image.Resampling.LANCZOS) for im in images]
    sample = images[:: max(1, math.ceil(len(images) / 16))]
    stacked = Image.new("RGB", (images[0].width, images[0].height * len(sample)))
    for i, im in enumerate(sample):
        stacked.paste(im, (0, i * im.height))
    palette = stacked.quantize(colors, method=Image.Quantize.MAXCOVERAGE, dither=Image.Dither.NONE)
    indexed = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    buf = io.BytesIO()
    indexed[0].save(buf, format="GIF", save_all=True, append_images=indexed[1:], loop=0,
                    duration=_gif_delays_ms(len(indexed), float(fps)), optimize=True)
    return buf.getvalue()


def check_gif_path(path: str | Path, field: str = "path") -> None:
    """Refuse a file name that does not end in ``.gif`` (what :func:`save_animation` writes), naming ``field``."""
    if Path(path).suffix.lower() != ".gif":
        raise ValueError(f"{field}={str(path)!r}: the animation is written as a GIF; give a file name ending in .gif")


def save_animation(
    frames: np.ndarray,
    path: str | Path,
    fps: float = 20,
    *,
    every: int = 1,
    size: tuple[int, int] | None = None,
    colors: int = 128,
) -> Path:
    """Save ``frames`` (``[T, H, W, 3]`` uint8) as an animated, looping GIF at ``path``; the
    arguments are :func:`animation_bytes`'. Returns the path. ``path`` must end in ``.gif``: the
    data is a GIF whatever the name says (a ``.png`` or ``.mp4`` path got GIF bytes before session 42)."""
    check_gif_path(path)
    data = animation_bytes(frames, fps, every=every, size=size, colors=colors)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def trajectory_traces(
    rollout: TensorDictBase, episode: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-step hand–target distance and control cost (``[T]`` each) of one episode of a rollout
    (``[N, T]``), or their means over the episodes if ``episode`` is None."""
    distance = rollout.get(("next", "distance"))[..., 0].double()
    cost = rollout.get(("next", "control_cost"))[..., 0].double()
    if episode is None:
        return distance.mean(0).numpy(), cost.mean(0).numpy()
    return distance[episode].numpy(), cost[episode].numpy()


def plot_traces(traces: Mapping[str, tuple[np.ndarray, np.ndarray]]):
    """Fig 4.10: (a) hand–target distance and (b) control cost per time step, one line per label.

    ``traces`` maps a label (e.g. "initial policy", "iteration 50") to ``(distance, cost)``,
    arrays ``[T]`` such as :func:`trajectory_traces` returns. Returns a matplotlib ``Figure``
    (not attached to pyplot; save it with ``fig.savefig``).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 3.4), layout="constrained")
    FigureCanvasAgg(fig)
    ax_d, ax_c = fig.subplots(1, 2)
    for label, (distance, cost) in traces.items():
        distance, cost = np.asarray(distance), np.asarray(cost)
        steps = np.arange(1, len(distance) + 1)
        ax_d.plot(steps, distance, label=label)
        ax_c.plot(steps, cost, label=label)
    ax_d.set(xlabel="time step", ylabel="distance [m]", title="(a) distance")
    ax_c.set(xlabel="time step", ylabel="control cost [(N m)²]", title="(b) control costs")
    ax_d.legend()
    return fig
