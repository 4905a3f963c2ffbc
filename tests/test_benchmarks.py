"""Every benchmark script starts as the README runs it (``python benchmarks/<name>.py``).

Run as a script, a benchmark's folder comes first on ``sys.path``, where ``benchmarks/mujoco.py``
shadows the ``mujoco`` package that torchrl imports; ``--help`` gets past every import at module
level. No timing here: the numbers belong to the scripts themselves.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = sorted(f for f in os.listdir(os.path.join(REPO, "benchmarks")) if f.endswith(".py"))


@pytest.mark.parametrize("script", SCRIPTS)
def test_benchmark_script_starts(script, tmp_path):
    p = subprocess.run([sys.executable, os.path.join(REPO, "benchmarks", script), "--help"], cwd=str(tmp_path),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "usage:" in p.stdout


def _peers_harness():
    from ._benchmarks import load_benchmark

    return load_benchmark("peers", "peers_harness_test")


def test_peer_restarts_follow_the_rule_of_iw_pgpe_ob_plus():
    """The restart rule the peers get (benchmarks/peers.py) is the library's: a search restarts
    after `patience` iterations that beat none of its own best, the best ended search (by its
    last iteration's mean return) is kept, and the run ends on it unless the last search scores
    higher."""
    import math

    import torch

    from pgpe_rl.estimators import keep_best_search, stagnation_restart

    peers = _peers_harness()
    g = torch.Generator().manual_seed(3)
    returns = [torch.randn(4, generator=g, dtype=torch.float64) + (0.0 if k < 6 else 3.0) for k in range(14)]
    rule = peers._PeerRestarts(patience=2, dim=3, seed=0)
    tau, best, stale = torch.ones(1, 3, dtype=torch.float64), torch.full((1,), -math.inf, dtype=torch.float64), torch.zeros(1, dtype=torch.int64)
    inc = (torch.full((1,), -math.inf, dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64), torch.ones(1, 3, dtype=torch.float64))
    restarts = 0
    for k, r in enumerate(returns):
        centre, stdev = torch.full((3,), float(k), dtype=torch.float64), torch.full((3,), 0.1 * k, dtype=torch.float64)
        fresh = rule.observe(r, centre, stdev)
        ended = (r.mean().reshape(1), centre.reshape(1, 3), stdev.reshape(1, 3))
        _, best, stale, restarted = stagnation_restart(tau, best, stale, r.reshape(1, 4), 2, 1.0, reset_best=True)
        inc = keep_best_search(inc, ended, restarted)
        assert (fresh is not None) == bool(restarted), k
        restarts += int(bool(restarted))
        last = -math.inf if bool(restarted) else float(r.mean())
    assert restarts >= 2
    assert rule.inc_score == float(inc[0])
    expect = None if not float(inc[0]) > last else (inc[1][0], inc[2][0])
    got = rule.final()
    assert (got is None) == (expect is None)
    if got is not None:
        assert torch.equal(got[0], expect[0]) and torch.equal(got[1], expect[1])


def test_peers_reach_task_runs_the_model_pgpe_train_runs():
    """benchmarks/peers.py's reach-2dof is the task `pgpe-train env=reach_2dof` builds (the
    default reach model, not a variant pinned in the benchmark), with that model's threshold;
    `--reach-model original` swaps model and threshold together."""
    from omegaconf import OmegaConf

    from pgpe_rl.config import TrainConfig

    peers = _peers_harness()
    cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig).env, OmegaConf.load(os.path.join(REPO, "configs", "env", "reach_2dof.yaml")))
    task = peers.TASKS["reach_2dof"]
    assert task.env_cfg().reach_model == cfg.reach_model
    assert task.threshold == peers.REACH_THRESHOLDS[cfg.reach_model]
    old = task.with_reach_model("original")
    assert (old.env_cfg().reach_model, old.threshold) == ("original", peers.REACH_THRESHOLDS["original"])
    assert peers.TASKS["mountain_car"].with_reach_model("original") == peers.TASKS["mountain_car"]
    for model in peers.REACH_THRESHOLDS:  # each model has its own peer grids
        key = task.with_reach_model(model).grid_key
        assert peers.EVOTORCH_LRS[key] and peers.MUSHROOM_EPS[key]



def test_estimator_benchmark_runs_its_table(tmp_path):
    """benchmarks/estimator.py end to end on two small shapes (one of them past one chunk, so its
    loss and ``ours`` rows run the compiled pass): every column printed, the relative errors
    against the composition small (the timings are the script's own business)."""
    p = subprocess.run([sys.executable, os.path.join(REPO, "benchmarks", "estimator.py"), "--repeats", "1", "--threads", "1",
                        "--shapes", "300x12", "2000x100"], cwd=str(tmp_path), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    wall = p.stdout.split("wall-clock")[1].split("CPU time")[0]
    rows = [line.split() for line in wall.strip().splitlines()[1:]]
    assert [r[:2] for r in rows] == [["300", "12"], ["2000", "100"]]
    assert all(len(r) == 13 for r in rows), rows  # M d loss ours direct chunked composed 3 ratios GB/s %stream err
    assert all(float(r[-1]) < 1e-4 for r in rows), rows  # max rel err of loss, ours and the bare forms
