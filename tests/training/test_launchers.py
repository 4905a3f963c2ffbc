"""Sweeps through Hydra's launchers (the optional extra ``pgpe_rl[launchers]``): seeds in parallel
with joblib give the runs of a sequential sweep, bit for bit; the SLURM config runs through the
submitit SLURM launcher with submitit's local executor."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import pytest

from pgpe_rl.checkpoint import latest_checkpoint
from pgpe_rl.train import train

from ._util import REPO, cli, compose_cfg

RUN = ["env=toy", "trials=2", "episodes=4", "iterations=3", "eval_episodes=3", "logger.progress=false", "logger.plot=false"]


def _need(module: str, what: str):
    try:
        found = importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:  # not even the namespace package hydra_plugins
        found = False
    if not found:
        pytest.skip(f"{what} is not installed (the optional extra: pip install 'pgpe_rl[launchers]')")


def _same_as_in_process(sweep, seeds, tmp_path, *extra):
    for s in seeds:
        run = sweep / f"{s}_seed{s}"  # job s of the sweep seed=0,1
        ckpt = latest_checkpoint(str(run))
        assert ckpt is not None and ckpt["iteration"] == 3, sorted(os.listdir(sweep))
        ref_dir = tmp_path / f"ref{s}"
        train(compose_cfg(*RUN, *extra, f"seed={s}"), run_dir=str(ref_dir))
        assert ckpt["history"] == latest_checkpoint(str(ref_dir))["history"], s  # every scalar, bit for bit


def test_joblib_launcher_runs_seeds_in_parallel_with_the_bits_of_sequential_runs(tmp_path):
    """Each job also collects with two worker processes, spawned from inside joblib's (loky)
    worker; the references collect the same two shards in this process."""
    _need("hydra_plugins.hydra_joblib_launcher", "hydra-joblib-launcher")
    sweep = tmp_path / "sweep"
    p = cli(["-m", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "seed=0,1", *RUN, "collector.workers=2",
             f"hydra.sweep.dir={sweep}"], cwd=str(tmp_path))
    out, _ = p.communicate(timeout=600)
    assert p.returncode == 0, out[-3000:]
    assert "Joblib.Parallel(n_jobs=2" in out, out[-3000:]
    _same_as_in_process(sweep, (0, 1), tmp_path, "collector.shards=2")


def test_slurm_launcher_config_through_submitit_local_executor(tmp_path):
    _need("hydra_plugins.hydra_submitit_launcher", "hydra-submitit-launcher")
    sweep = tmp_path / "sweep"
    p = subprocess.Popen(
        [sys.executable, "-m", "tests.training._submitit_local", "-m", "hydra/launcher=slurm",
         "hydra.launcher.partition=debug", "hydra.launcher.timeout_min=10", "seed=0,1", *RUN, f"hydra.sweep.dir={sweep}"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONPATH": REPO + os.pathsep + os.environ.get("PYTHONPATH", "")},
    )
    out, _ = p.communicate(timeout=600)
    assert p.returncode == 0, out[-3000:]
    assert "submitit executor: LocalExecutor for cluster='slurm'" in out, out[-3000:]
    assert "Submitit 'slurm' sweep output dir" in out, out[-3000:]
    assert (sweep / ".submitit").is_dir()  # the jobs' pickles and logs, as on the cluster
    _same_as_in_process(sweep, (0, 1), tmp_path)
