"""Pictures of reaching episodes: frames, filmstrips (Figs 4.11, 4.13, 4.15), traces (Fig 4.10).

Offscreen rendering needs an OpenGL backend chosen before ``mujoco`` is first imported:
``MUJOCO_GL=egl`` (``pgpe_rl.envs.humanoid`` sets it by default on a machine without a display).

Typical use, from a rollout ``td = env.rollout(100, policy)`` of a :class:`HumanoidReachEnv`::

    qpos = episode_qpos(env, td, episode=0)                  # [T + 1, nq], from the observations
    frames = render_frames(env.model, qpos)                  # [T + 1, H, W, 3] uint8
    save_frames(frames, "frames/")                           # frame_000.png, ...
    save_filmstrip("strip.png", frames, steps=[0, 2, 4, 6, 10, 20])
    fig = plot_traces({"learned": trajectory_traces(td, episode=0)})
    fig.savefig("traces.png")

The committed ``docs/figures/reach2dof_filmstrip.png`` is made by ``scripts/make_filmstrip.py``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase

from pgpe_rl.envs.humanoid import HumanoidReachEnv

__all__ = [
    "episode_qpos",
    "plot_traces",
    "render_frames",
    "save_filmstrip",
    "save_frames",
    "filmstrip",
    "trajectory_traces",
]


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
        raise RuntimeError(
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
