"""TensorBoard for real: serve a run's logs on 127.0.0.1 and read its scalars back over HTTP."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request

from pgpe_rl.checkpoint import latest_checkpoint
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
