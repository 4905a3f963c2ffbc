"""Iteration time of training with 1 vs K collection workers (``collector.workers``), same run.

For the upper-body humanoid reaching with 9 DoF (N = 64 episodes of T = 100 steps, MuJoCo) and the
mountain car (N = 10⁴ episodes of T = 40), one trial each, this builds one training run per
number of workers from the packaged configs (``collector.workers=K``, backend ``local``: TorchRL
``ParallelEnv`` worker processes) and times, interleaved iteration by iteration so that the
machine's load hits every column alike:

* ``collect``: ``_Run.collect`` (θ ~ p(θ|ρ), the rollouts, the records; with K > 1 also sending θ
  and gathering the trajectories);
* ``update``: ``_Run.update`` (store, loss, gradient, step), which runs in the training process
  whatever K is;

and prints the medians, the speed-up t(1)/t(K) of an iteration and of its collection, the
one-off start of the workers, and whether every run drew the same returns (these tasks draw
nothing inside a rollout, so any split gives the same bits). The method is PGPE-OB by default
(``--algo``): without sample reuse the update costs the same every iteration.

With K = 1 the run collects in-process, and it already uses the machine's cores where the
engines do (torch's intra-op threads for N = 10⁴, MuJoCo's thread pool for the 64 simulations);
with K workers each worker has one thread. On a machine shared with other jobs the ratios are
the meaningful numbers.

    python benchmarks/scale.py [--repeats 5] [--workers 1 2] [--tasks reach_9dof mountain_car]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

# Run as a script, this folder comes first on sys.path, and its mujoco.py would shadow the mujoco
# package here and in the spawned workers (which inherit sys.path): the repository root instead.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

import torch  # noqa: E402

TASKS = {"reach_9dof": 64, "mountain_car": 10_000}


def _cfg(task: str, episodes: int, workers: int, algo: str):
    from hydra import compose, initialize_config_module

    from pgpe_rl.config import register_configs

    register_configs()
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        return compose("config", overrides=[
            f"env={task}", f"algo={algo}", "trials=1", f"episodes={episodes}", "eval_episodes=1",
            "logger=none", f"collector.workers={workers}",
        ])


def bench(task: str, episodes: int, workers: list[int], repeats: int, algo: str) -> list[dict]:
    from pgpe_rl.train import _Run

    tmp = tempfile.mkdtemp(prefix="pgpe_scale_")
    runs = {k: _Run(_cfg(task, episodes, k, algo), os.path.join(tmp, f"w{k}")) for k in workers}
    times = {k: {"collect": [], "update": []} for k in workers}
    startup, same = {}, True
    try:
        for it in range(repeats + 1):  # iteration 0: the workers start (timed apart), caches warm
            returns = {}
            for k, run in runs.items():
                t0 = time.perf_counter()
                batch = run.collect(it)
                t1 = time.perf_counter()
                run.update(batch.records)
                t2 = time.perf_counter()
                returns[k] = batch.returns
                if it == 0:
                    startup[k] = t1 - t0
                else:
                    times[k]["collect"].append(t1 - t0)
                    times[k]["update"].append(t2 - t1)
            first = returns[workers[0]]
            same = same and all(torch.equal(first, r) for r in returns.values())
    finally:
        for run in runs.values():
            run.close()
        shutil.rmtree(tmp, ignore_errors=True)
    base = workers[0]
    rows = []
    for k in workers:
        c, u = statistics.median(times[k]["collect"]), statistics.median(times[k]["update"])
        it = statistics.median([a + b for a, b in zip(times[k]["collect"], times[k]["update"])])
        rows.append({"task": task, "N": episodes, "K": k, "startup": startup[k], "collect": c, "update": u, "iteration": it})
    it0 = rows[0]["iteration"]
    c0 = rows[0]["collect"]
    for r in rows:
        r["speedup"] = it0 / r["iteration"]
        r["collect_speedup"] = c0 / r["collect"]
        r["same"] = same
    assert rows[0]["K"] == base
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=5, help="timed iterations per run (after one warm-up)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    p.add_argument("--algo", default="pgpe_ob")
    args = p.parse_args()
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    print(f"{os.cpu_count()} CPUs, torch threads in the training process: {torch.get_num_threads()}; "
          f"algo={args.algo}; medians of {args.repeats} iterations, interleaved")
    header = f"{'task':<13} {'N':>6} {'workers':>7} {'start s':>8} {'collect s':>10} {'update s':>9} {'iter s':>8} {'iter t1/tK':>10} {'collect t1/tK':>13} {'same bits':>9}"
    print(header)
    print("-" * len(header))
    for task in args.tasks:
        for r in bench(task, TASKS[task], args.workers, args.repeats, args.algo):
            print(f"{r['task']:<13} {r['N']:>6} {r['K']:>7} {r['startup']:>8.2f} {r['collect']:>10.3f} {r['update']:>9.3f} "
                  f"{r['iteration']:>8.3f} {r['speedup']:>10.2f} {r['collect_speedup']:>13.2f} {'yes' if r['same'] else 'NO':>9}")


if __name__ == "__main__":
    main()
