"""Peak memory and seconds per iteration of ``pgpe-train env=gym`` at the default population.

Runs the CLI a user runs, ``pgpe-train env=gym env.id=<id> trials=10 episodes=10`` (IW-PGPE-OB+,
normalised), as a child process, three times: with ``iterations=1`` and ``iterations=1+K``,
evaluating only at the start and the end (``eval_every`` large), and with ``iterations=1+K`` as a
default run evaluates, after every iteration. From the first two, over K, the time of a training
iteration (collect → store → loss → step → refresh); the first run's time is the start-up plus
two evaluations. From the first and the third, over K, **the time of an iteration as a default run
pays it**: a training iteration and its evaluation of 2E episodes per trial (E =
``eval_episodes``: env=gym's default 10, ``configs/env/gym.yaml``; before session 32 it was
config.yaml's 100, ``--set eval_episodes=100`` gives that path again). The peak resident memory
is the children's (``getrusage(RUSAGE_CHILDREN).ru_maxrss``, the largest of the runs).

    python benchmarks/gym_cli.py [--id Hopper-v5] [--k 3] [--trials 10] [--episodes 10] [--set collector.workers=2]

``--set KEY=VALUE`` (repeatable) adds an override to every run, e.g. ``collector.workers=2`` for
TorchRL's ``MultiSyncCollector`` of 2 processes; the peak is then that of the largest single
process (``ru_maxrss`` of the children is a maximum, not a sum).

Before issue 13 the same command stopped at once (a dtype error, then "episode 0 signalled done
at step 7"); with a wrapper and torchrl's GymEnv the issue measured 21 GB for 100 training
processes and ~98 s per iteration on 2 cores. Numbers of this script are in ``docs/gym.md``.
"""

from __future__ import annotations

import argparse
import resource
import shutil
import subprocess
import sys
import tempfile
import time


def run(args: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pgpe_rl.train", *args], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--id", default="Hopper-v5")
    p.add_argument("--k", type=int, default=3, help="training iterations timed (beyond the first)")
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an extra override of both runs")
    a = p.parse_args()
    tmp = tempfile.mkdtemp(prefix="gym_cli_")
    common = ["env=gym", f"env.id={a.id}", f"trials={a.trials}", f"episodes={a.episodes}", "env.normalize_obs=true",
              "algo=iw_pgpe_ob_plus", "logger.progress=false", "logger.plot=false", *a.set]
    rare = [*common, "eval_every=100000"]
    try:
        t1 = run([*rare, "iterations=1", f"hydra.run.dir={tmp}/a"])
        tk = run([*rare, f"iterations={1 + a.k}", f"hydra.run.dir={tmp}/b"])
        td = run([*common, f"iterations={1 + a.k}", f"hydra.run.dir={tmp}/c"])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    peak_gib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20
    e = eval_episodes(a.set)
    extra = "".join(f" {o}" for o in a.set)
    print(f"pgpe-train env=gym env.id={a.id} trials={a.trials} episodes={a.episodes}{extra} (eval_episodes={e}, IW-PGPE-OB+, normalised)")
    print(f"peak resident memory: {peak_gib:.2f} GiB" + (" (the largest single process)" if any(o.startswith("collector.") for o in a.set) else ""))
    print(f"one training iteration: {(tk - t1) / a.k:.2f} s   (start-up + 2 evaluations of {2 * e * a.trials} episodes + 1 iteration: {t1:.1f} s)")
    print(f"one iteration as a default run pays it (training + an evaluation of {2 * e * a.trials} episodes): {(td - t1) / a.k:.2f} s")


def eval_episodes(overrides: list[str]) -> int:
    """E of the runs: an ``eval_episodes=`` override, or env=gym's composed default."""
    from hydra import compose, initialize_config_module

    from pgpe_rl.config import register_configs

    register_configs()
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        return int(compose("config", overrides=["env=gym", *overrides]).eval_episodes)


if __name__ == "__main__":
    main()
