"""TensorBoard for real: serve a run's logs on 127.0.0.1 and read its scalars back over HTTP; the
reach tasks' videos (logger.video_every) read back from the event files."""

from __future__ import annotations

import glob
import io
import json
import os
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request

import numpy as np
import pytest
import torch
from PIL import Image, ImageSequence

from pgpe_rl.checkpoint import latest_checkpoint
from pgpe_rl.config import ConfigError, validate
from pgpe_rl.monitoring import RunLogger
from pgpe_rl.train import train

from ._util import compose_cfg


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str):
    with urllib.request.urlopen(url, timeout=60) as r:
        return json.loads(r.read().decode())


def _poll(url: str, done, guard: float = 600.0):
    """GET ``url`` until ``done(reply)``: TensorBoard starts, then loads the event files in the
    background, at a pace set by the machine's load. ``guard`` only stops a hang; nothing here
    measures time."""
    reply, t0 = None, time.monotonic()
    while time.monotonic() - t0 < guard:
        try:
            reply = _get(url)
            if done(reply):
                return reply
        except OSError:  # not listening yet, or a read that timed out
            pass
        time.sleep(0.5)
    return reply


def test_tensorboard_serves_the_run_scalars(tmp_path):
    train(compose_cfg("env=toy", "trials=2", "episodes=4", "iterations=5", "eval_episodes=4", "logger.progress=false", "logger.plot=false"),
          run_dir=str(tmp_path))
    history = latest_checkpoint(str(tmp_path))["history"]
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "tensorboard.main", "--logdir", str(tmp_path / "tb"), "--host", "127.0.0.1",
         "--port", str(port), "--reload_interval", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        want = {"eval/expected_return", "diag/ess", "train/return_mean"}
        tags = _poll(f"{base}/data/plugin/scalars/tags", lambda t: want <= set(t.get(".", {})))
        assert tags and "." in tags, f"tensorboard did not serve the run: {tags}"
        served = set(tags["."])
        assert want <= served
        query = urllib.parse.urlencode({"run": ".", "tag": "eval/expected_return"})
        # all 6 points, not the first ones it has read so far
        points = _poll(f"{base}/data/plugin/scalars/scalars?{query}", lambda pts: len(pts) >= 6)
        expected = [(s, v) for t, s, v in history if t == "eval/expected_return"]
        assert [p[1] for p in points] == [s for s, _ in expected] == list(range(6))
        for (_, _, value), (_, want) in zip(points, expected):
            assert abs(value - want) < 1e-5 * max(1.0, abs(want))
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# -- videos ---------------------------------------------------------------------------------------
def _tb_images(tb_dir: str, tag: str = "video/mean_policy") -> list:
    """The image events of ``tag`` in the event files of ``tb_dir`` (ImageEvent: step, width,
    height, encoded_image_string), read by TensorBoard's own EventAccumulator."""
    from tensorboard.backend.event_processing.event_accumulator import IMAGES, EventAccumulator

    acc = EventAccumulator(tb_dir, size_guidance={IMAGES: 0})  # 0: keep every event
    acc.Reload()
    return acc.Images(tag) if tag in acc.Tags()["images"] else []


def _gif_frames(gif: bytes) -> list[np.ndarray]:
    with Image.open(io.BytesIO(gif)) as im:
        assert im.format == "GIF"
        return [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]


def _frames(t: int = 5, h: int = 12, w: int = 20) -> np.ndarray:
    frames = np.full((t, h, w, 3), 90, dtype=np.uint8)
    for i in range(t):
        frames[i, 2:6, 2 * i : 2 * i + 4] = (250, 40, 30)
    return frames


def test_log_video_writes_a_gif_image_summary(tmp_path):
    logger = RunLogger(str(tmp_path), tensorboard=True, csv_file=False)
    frames = _frames()
    logger.log_video("video/mean_policy", frames, step=7, fps=10)
    logger.close()
    (event,) = _tb_images(str(tmp_path / "tb"))
    assert (event.step, event.width, event.height) == (7, 20, 12)
    back = _gif_frames(event.encoded_image_string)
    assert len(back) == 5
    for got, want in zip(back, frames):
        np.testing.assert_array_equal(got, want)
    with Image.open(io.BytesIO(event.encoded_image_string)) as im:
        assert im.info["duration"] == 100  # 10 fps
    # the same GIF kept beside the event files (what a resume writes again)
    assert (tmp_path / "videos" / "mean_policy" / "000007.gif").read_bytes() == event.encoded_image_string
    with pytest.raises(KeyError, match="unknown video tag 'video/other'"):
        RunLogger(str(tmp_path / "x"), tensorboard=False, csv_file=False).log_video("video/other", frames, 1)


def test_log_video_without_tensorboard_writes_nothing(tmp_path):
    logger = RunLogger(str(tmp_path), tensorboard=False, csv_file=False)
    logger.log_video("video/mean_policy", _frames(), step=1)
    logger.close()
    assert os.listdir(tmp_path) == []


def test_resume_writes_the_checkpointed_videos_once_and_drops_the_later_ones(tmp_path):
    run = str(tmp_path)
    logger = RunLogger(run, tensorboard=True, csv_file=False)
    for step in (1, 2, 3):
        logger.log({"train/return_mean": float(step)}, step)
        logger.log_video("video/mean_policy", _frames(3 + step), step)
    history = [h for h in logger.history if h[1] <= 2]  # the checkpoint after iteration 2
    logger.close()  # killed after iteration 3, before its checkpoint
    open(os.path.join(run, "videos", "mean_policy", "000004.gif.tmp"), "wb").close()  # a write cut short
    RunLogger(run, tensorboard=True, csv_file=False, history=history).close()
    events = _tb_images(os.path.join(run, "tb"))
    assert [e.step for e in events] == [1, 2]
    assert [len(_gif_frames(e.encoded_image_string)) for e in events] == [4, 5]
    assert sorted(os.listdir(os.path.join(run, "videos", "mean_policy"))) == ["000001.gif", "000002.gif"]
    RunLogger(run, tensorboard=True, csv_file=False).close()  # a new run in the same directory
    assert _tb_images(os.path.join(run, "tb")) == [] and os.listdir(os.path.join(run, "videos", "mean_policy")) == []


def test_a_resumed_reach_run_shows_each_video_once(tmp_path):
    """Killed after iteration 3's video, before its checkpoint: the resumed run logs it again."""
    train(_reach_cfg("logger.video_every=1"), str(tmp_path))
    os.unlink(tmp_path / "checkpoints" / "ckpt_00000003.pt")  # the newest; iteration 2's stays
    first = [e.encoded_image_string for e in _tb_images(str(tmp_path / "tb"))]
    train(compose_cfg(f"resume={tmp_path}"), None)
    events = _tb_images(str(tmp_path / "tb"))
    assert [e.step for e in events] == [1, 2, 3]
    assert [e.encoded_image_string for e in events] == first  # the same episodes


def _reach_cfg(*extra: str):
    return compose_cfg("env=reach_2dof", "trials=2", "episodes=2", "iterations=3", "eval_episodes=1", "env.horizon=12",
                       "logger.progress=false", "logger.plot=false", "logger.csv=false", *extra)


@pytest.mark.parametrize("algo", ["iw_pgpe_ob", "iw_reinforce_ob"])
def test_reach_videos_do_not_change_the_run(tmp_path, algo):
    torch.manual_seed(0)  # the global generator, checkpointed: the same start for both runs
    on = train(_reach_cfg(f"algo={algo}", "logger.video_every=1"), str(tmp_path / "on"))
    torch.manual_seed(0)
    off = train(_reach_cfg(f"algo={algo}", "logger.video_every=null"), str(tmp_path / "off"))
    assert on.params.keys() == off.params.keys()
    for key in on.params:
        assert torch.equal(on.params[key], off.params[key]), key
    assert torch.equal(on.mean_policy_return, off.mean_policy_return)
    on_ck, off_ck = latest_checkpoint(str(tmp_path / "on")), latest_checkpoint(str(tmp_path / "off"))
    assert torch.equal(on_ck["rng"]["torch"], off_ck["rng"]["torch"])
    events = _tb_images(str(tmp_path / "on" / "tb"))
    assert [e.step for e in events] == [1, 2, 3]
    for e in events:  # 13 poses (T = 12), every 2nd: 7 frames of 160x120 (held poses are merged)
        assert (e.width, e.height) == (160, 120)
        assert 1 <= len(_gif_frames(e.encoded_image_string)) <= 7
    assert _tb_images(str(tmp_path / "off" / "tb")) == []


def test_videos_every_k_iterations_and_the_last_on_reach_and_gym_tasks_only(tmp_path):
    train(_reach_cfg("logger.video_every=2", "iterations=5"), str(tmp_path / "reach"))
    assert [e.step for e in _tb_images(str(tmp_path / "reach" / "tb"))] == [2, 4, 5]
    train(compose_cfg("env=toy", "trials=1", "episodes=2", "iterations=2", "eval_episodes=1", "logger.progress=false",
                      "logger.plot=false", "logger.video_every=1"), str(tmp_path / "toy"))
    assert _tb_images(str(tmp_path / "toy" / "tb")) == [] and not glob.glob(str(tmp_path / "toy" / "videos" / "*" / "*"))
    from pgpe_rl.trainers.video import video_due

    # nothing is rendered for a writer that is off
    assert video_due(_reach_cfg("logger.video_every=1"), 1)
    assert not video_due(_reach_cfg("logger.video_every=1", "logger.tensorboard=false"), 1)


def test_without_offscreen_rendering_the_run_goes_on_without_videos(tmp_path, monkeypatch):
    import pgpe_rl.envs.render as render

    def no_gl(*args, **kwargs):
        raise render.RenderError("offscreen rendering failed; set MUJOCO_GL=egl ...")

    monkeypatch.setattr(render, "render_frames", no_gl)
    with pytest.warns(RuntimeWarning, match=r"logger\.video_every=1: no video of the mean policy \(offscreen rendering failed"):
        res = train(_reach_cfg("logger.video_every=1"), str(tmp_path))
    assert res.eval_steps.tolist() == [0, 1, 2, 3] and _tb_images(str(tmp_path / "tb")) == []


def test_the_video_shows_trial_0s_mean_policy(tmp_path):
    """PGPE: θ = η of trial 0 (a reaching Θ) moves the arm; η of trial 1 (Θ = 0) is another
    episode; both equal a rollout of a = Θᵀs on the bare env, rendered (not collect_linear)."""
    from pgpe_rl.envs.humanoid import HumanoidReachEnv
    from pgpe_rl.envs.render import episode_qpos, render_frames
    from pgpe_rl.train import _Run
    from pgpe_rl.trainers.video import EVERY, HEIGHT, WIDTH, mean_policy_frames

    for algo in ("iw_pgpe_ob", "iw_reinforce_ob"):
        cfg = _reach_cfg(f"algo={algo}", "env.dtype=float64")
        run = _Run(cfg, str(tmp_path / algo))
        try:
            env = HumanoidReachEnv("reach-2dof", 1, dtype=torch.float64)
            theta = env.posture_theta(np.array([0.6, 0.9]))  # [4, 2]
            with torch.no_grad():
                if run.family == "pgpe":
                    run.params.eta.copy_(torch.stack([theta.reshape(-1), torch.zeros(8, dtype=torch.float64)]))
                else:
                    run.params.mu.copy_(torch.stack([theta, torch.zeros_like(theta)]))
            for trial, th in ((0, theta), (1, torch.zeros_like(theta))):
                td = env.rollout(12, (lambda th: lambda td: td.set("action", td["observation"] @ th))(th))
                want = render_frames(env.model, episode_qpos(env, td, 0)[::EVERY], width=WIDTH, height=HEIGHT, camera="side")
                got = mean_policy_frames(run, trial=trial)
                np.testing.assert_array_equal(got, want)
            assert np.abs(got[-1].astype(int) - mean_policy_frames(run)[-1]).max() > 50  # the trials differ
        finally:
            run.close()


def test_video_every_is_validated():
    for bad in (0, -3):
        with pytest.raises(ConfigError, match=rf"logger\.video_every={bad}: must be a positive integer .* or null"):
            validate(compose_cfg(f"logger.video_every={bad}"))
    validate(compose_cfg("logger.video_every=1"))
    assert compose_cfg().logger.video_every == 25  # the CLI's logger (configs/logger/default.yaml)
    assert compose_cfg("logger=none").logger.video_every is None
    with pytest.raises(Exception, match="logger.video_every"):  # not an integer: refused while composing
        compose_cfg("logger.video_every=1.5")


def _gym_cfg(*extra: str):
    return compose_cfg("env=gym", "env.id=InvertedPendulum-v5", "env.horizon=30", "env.normalize_obs=true", "trials=2",
                       "episodes=4", "iterations=2", "eval_episodes=1", "logger.progress=false", "logger.plot=false",
                       "logger.csv=false", *extra)


def test_gym_videos_show_the_mean_policy_in_real_time_and_do_not_change_the_run(tmp_path):
    """env=gym runs log the video too (before: reach tasks only): trial 0's mean policy as
    load_policy rebuilds it from that iteration's checkpoint, rendered by Gymnasium at 160x160
    every k-th step, k the smallest that plays the task's render_fps (InvertedPendulum: 25) at
    ≤ 25 fps; the run's numbers are those of the same run without videos."""
    pytest.importorskip("gymnasium", reason="the gym extra is not installed")
    from pgpe_rl.learned import load_policy

    on = train(_gym_cfg("logger.video_every=1"), str(tmp_path / "on"))
    off = train(_gym_cfg("logger.video_every=null"), str(tmp_path / "off"))
    for key in on.params:
        assert torch.equal(on.params[key], off.params[key]), key
    assert torch.equal(on.mean_policy_return, off.mean_policy_return)
    events = _tb_images(str(tmp_path / "on" / "tb"))
    assert [e.step for e in events] == [1, 2] and all((e.width, e.height) == (160, 160) for e in events)
    want = load_policy(tmp_path / "on").frames(seed=0, every=None, size=(160, 160))  # the checkpoint of iteration 2
    got = _gif_frames(events[-1].encoded_image_string)
    assert 2 <= len(got) <= len(want) and _tb_images(str(tmp_path / "off" / "tb")) == []
    # the episode's last pose, up to the GIF's palette (a policy other than trial 0's ends elsewhere)
    assert np.abs(got[-1].astype(int) - want[-1].astype(int)).mean() < 0.5  # measured 0.07; trial 1's: 2.0
    other = load_policy(tmp_path / "on", trial=1).frames(seed=0, every=None, size=(160, 160))
    assert np.abs(got[-1].astype(int) - other[-1].astype(int)).mean() > np.abs(got[-1].astype(int) - want[-1].astype(int)).mean()
    with open(tmp_path / "on" / "videos" / "mean_policy" / "000002.gif", "rb") as f:
        assert f.read() == events[-1].encoded_image_string


def test_a_gym_task_that_cannot_render_is_skipped_with_a_warning(tmp_path, monkeypatch):
    pytest.importorskip("gymnasium", reason="the gym extra is not installed")
    import pgpe_rl.learned as learned

    def broken(*args, **kwargs):
        raise ValueError("env.id='InvertedPendulum-v5' cannot be rendered: no GL")

    monkeypatch.setattr(learned.LearnedPolicy, "frames", broken)
    with pytest.warns(RuntimeWarning, match=r"logger\.video_every=1: no video of the mean policy \(env\.id='InvertedPendulum-v5' cannot be rendered") as record:
        res = train(_gym_cfg("logger.video_every=1"), str(tmp_path))
    assert res.params and _tb_images(str(tmp_path / "tb")) == []
    assert len([w for w in record if "no video" in str(w.message)]) == 1  # one warning, not one per iteration
