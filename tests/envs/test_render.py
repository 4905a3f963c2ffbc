"""Tests of the pictures of humanoid episodes (offscreen rendering with MUJOCO_GL=egl)."""

from __future__ import annotations

import io

import matplotlib.image
import numpy as np
import pytest
import torch
from PIL import Image, ImageSequence

from pgpe_rl.envs.humanoid import HumanoidReachEnv
from pgpe_rl.envs.render import (
    animation_bytes,
    episode_qpos,
    filmstrip,
    plot_traces,
    render_frames,
    save_animation,
    save_filmstrip,
    save_frames,
    trajectory_traces,
)


@pytest.fixture(scope="module")
def episode():
    env = HumanoidReachEnv("reach-2dof", 2, dtype=torch.float64)
    td = env.rollout(6, lambda td: td.set("action", env.action_spec.zero()))
    return env, td


def test_episode_qpos_starts_at_the_initial_pose_and_follows_the_observations(episode):
    env, td = episode
    qpos = episode_qpos(env, td, episode=1)
    assert qpos.shape == (7, env.model.nq)
    np.testing.assert_array_equal(qpos[0], 0.0)
    # the observation is in fractions of the joint ranges: back to radians within rounding
    np.testing.assert_allclose(qpos[-1], env.qpos()[1], rtol=1e-14, atol=1e-15)


def test_frames_show_the_pose(episode, tmp_path):
    env, td = episode
    qpos = episode_qpos(env, td, episode=0)
    frames = render_frames(env.model, qpos[[0, 0, -1]], width=64, height=48)
    assert frames.shape == (3, 48, 64, 3) and frames.dtype == np.uint8
    assert frames[0].std() > 0  # not blank
    np.testing.assert_array_equal(frames[0], frames[1])  # same pose, same picture
    assert np.abs(frames[0].astype(int) - frames[2]).sum() > 0  # the arm moved
    paths = save_frames(frames, tmp_path / "frames")
    assert [p.name for p in paths] == ["frame_000.png", "frame_001.png", "frame_002.png"]
    back = matplotlib.image.imread(paths[2])
    np.testing.assert_array_equal((back[..., :3] * 255).round().astype(np.uint8), frames[2])


def test_filmstrip_puts_the_chosen_steps_side_by_side(episode, tmp_path):
    frames = np.random.default_rng(0).integers(0, 255, size=(5, 8, 6, 3), dtype=np.uint8)
    strip = filmstrip(frames, [0, 3, 4], gap=2)
    assert strip.shape == (8, 3 * 6 + 2 * 2, 3)
    np.testing.assert_array_equal(strip[:, 8:14], frames[3])
    assert (strip[:, 6:8] == 255).all()
    with pytest.raises(ValueError, match=r"\[5\] outside"):
        filmstrip(frames, [0, 5])
    path = save_filmstrip(tmp_path / "strip.png", frames, [0, 3, 4], title="test")
    assert matplotlib.image.imread(path).shape[1] == 3 * 6


def test_traces_plot_distance_and_control_cost_per_step(episode):
    _, td = episode
    distance, cost = trajectory_traces(td, episode=0)
    np.testing.assert_array_equal(distance, td["next", "distance"][0, :, 0].numpy())
    mean_distance, _ = trajectory_traces(td)
    np.testing.assert_allclose(mean_distance, td["next", "distance"][..., 0].mean(0).numpy())
    fig = plot_traces({"Θ = 0": (distance, cost)})
    ax_d, ax_c = fig.axes
    np.testing.assert_array_equal(ax_d.lines[0].get_ydata(), distance)
    np.testing.assert_array_equal(ax_c.lines[0].get_ydata(), cost)
    np.testing.assert_array_equal(ax_d.lines[0].get_xdata(), np.arange(1, 7))


# -- animations -----------------------------------------------------------------------------------
def _decode(gif: bytes) -> tuple[list[np.ndarray], list[int]]:
    """The GIF's frames as RGB arrays (composited, as a viewer shows them) and their delays [ms]."""
    im = Image.open(io.BytesIO(gif))
    frames, delays = [], []
    for frame in ImageSequence.Iterator(im):
        frames.append(np.asarray(frame.convert("RGB")))
        delays.append(frame.info["duration"])
    return frames, delays


def _moving_square(t: int = 7, h: int = 24, w: int = 32) -> np.ndarray:
    """``t`` distinct frames in 3 colours: a red square moving right over a blue-grey background."""
    frames = np.empty((t, h, w, 3), dtype=np.uint8)
    frames[:] = (40, 60, 90)
    frames[:, h - 4 :] = (200, 200, 200)
    for i in range(t):
        frames[i, 6:14, 2 + 3 * i : 10 + 3 * i] = (255, 30, 20)
    return frames


def test_animation_plays_every_frame_at_fps(tmp_path):
    frames = _moving_square()
    path = save_animation(frames, tmp_path / "a" / "anim.gif", fps=20)
    with Image.open(path) as im:
        assert im.format == "GIF" and im.size == (32, 24) and im.info.get("loop") == 0  # loops forever
    back, delays = _decode(path.read_bytes())
    assert len(back) == 7 and delays == [50] * 7
    for got, want in zip(back, frames):  # 3 colours: the palette holds them exactly
        np.testing.assert_array_equal(got, want)


def test_animation_stride_and_size():
    frames = _moving_square()
    back, delays = _decode(animation_bytes(frames, 10, every=2))
    assert len(back) == 4 and delays == [100] * 4  # frames 0, 2, 4, 6
    for got, want in zip(back, frames[::2]):
        np.testing.assert_array_equal(got, want)
    back, _ = _decode(animation_bytes(frames, 10, size=(16, 12)))
    assert len(back) == 7 and back[0].shape == (12, 16, 3)


def test_animation_delays_are_whole_centiseconds_and_add_up_to_the_length():
    back, delays = _decode(animation_bytes(_moving_square(), 30))
    assert len(back) == 7 and set(delays) <= {30, 40}  # 33.3 ms as 3 or 4 cs
    starts = np.cumsum([0, *delays])
    np.testing.assert_allclose(starts, 1000 * np.arange(8) / 30, atol=5)  # each frame on time, ± 0.5 cs


def test_a_held_pose_is_one_frame_for_its_time():
    frames = _moving_square(3)[[0, 0, 0, 1, 2, 2]]
    back, delays = _decode(animation_bytes(frames, 20))
    assert delays == [150, 50, 100]  # Pillow merges identical consecutive frames
    shown = [f for f, d in zip(back, delays) for _ in range(d // 50)]  # one per 50 ms
    assert len(shown) == len(frames)
    for got, want in zip(shown, frames):
        np.testing.assert_array_equal(got, want)


def test_the_palette_holds_a_colour_that_appears_late():
    frames = _moving_square()
    red = np.all(frames == (255, 30, 20), axis=-1)
    frames[red] = (200, 200, 200)  # a grey square moves ...
    frames[5][red[5]] = (255, 30, 20)  # ... red in frame 5 only
    back, _ = _decode(animation_bytes(frames, 20))
    assert len(back) == 7
    np.testing.assert_array_equal(back[5], frames[5])


def test_animation_starts_at_the_rendered_initial_pose(episode):
    """Rendered frames have shading (thousands of colours): within quantisation of the render, the
    small red target included (a median-cut palette turns it grey: errors of ~160 levels)."""
    env, td = episode
    qpos = episode_qpos(env, td, episode=0)
    frames = render_frames(env.model, qpos, width=160, height=120)
    back, delays = _decode(animation_bytes(frames, 10, every=2))
    assert back[0].shape == (120, 160, 3) and sum(delays) == 100 * len(frames[::2])
    first = render_frames(env.model, qpos[:1], width=160, height=120)[0].astype(int)
    err = np.abs(back[0].astype(int) - first)
    assert err.mean() < 3 and err.max() <= 24, (err.mean(), err.max())
    assert np.abs(back[0].astype(int) - frames[-1]).max() > 24 or len(back) == 1  # not any frame


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"frames": np.zeros((2, 4, 4, 3))}, TypeError, r"frames: expected dtype uint8.*float64"),
        ({"frames": np.zeros((2, 4, 4), np.uint8)}, ValueError, r"frames: expected shape \[T, H, W, 3\].*\[2, 4, 4\]"),
        ({"frames": np.zeros((2, 4, 4, 4), np.uint8)}, ValueError, r"frames: .*\[2, 4, 4, 4\]"),
        ({"frames": np.zeros((0, 4, 4, 3), np.uint8)}, ValueError, r"frames: .*\[0, 4, 4, 3\]"),
        ({"fps": 0}, ValueError, r"fps: expected a number in \(0, 50\], got 0"),
        ({"fps": -5.0}, ValueError, r"fps: .*got -5.0"),
        ({"fps": float("nan")}, ValueError, r"fps: .*got nan"),
        ({"fps": 60}, ValueError, r"fps: .*got 60"),
        ({"every": 0}, ValueError, r"every: expected an integer >= 1, got 0"),
        ({"every": 1.5}, ValueError, r"every: .*got 1.5"),
        ({"colors": 1}, ValueError, r"colors: expected an integer in \[2, 256\], got 1"),
        ({"colors": 257}, ValueError, r"colors: .*got 257"),
        ({"size": (0, 4)}, ValueError, r"size\[0\] \(width\): .*got 0"),
        ({"size": (4,)}, ValueError, r"size: expected \(width, height\)"),
    ],
)
def test_bad_animation_input_is_refused_naming_the_argument(tmp_path, kwargs, error, message):
    args = {"frames": _moving_square(2), "fps": 20, **kwargs}
    with pytest.raises(error, match=message):
        save_animation(args.pop("frames"), tmp_path / "bad.gif", **args)
    assert not (tmp_path / "bad.gif").exists()
