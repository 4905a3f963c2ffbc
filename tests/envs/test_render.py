"""Tests of the pictures of humanoid episodes (offscreen rendering with MUJOCO_GL=egl)."""

from __future__ import annotations

import matplotlib.image
import numpy as np
import pytest
import torch

from pgpe_rl.envs.humanoid import HumanoidReachEnv
from pgpe_rl.envs.render import (
    episode_qpos,
    filmstrip,
    plot_traces,
    render_frames,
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
