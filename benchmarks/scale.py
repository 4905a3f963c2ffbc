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

and prints the medians, the ratio t(1 worker)/t(K workers) of an iteration and of its collection
(> 1: the workers are faster), the one-off start of the workers (spawning K processes that import
torch), and whether every run drew the same returns (these tasks draw nothing inside a rollout,
so any split gives the same bits). The method is PGPE-OB by default (``--algo``): without sample
reuse the update costs the same every iteration.

Each variant is timed with the training process at its own torch thread count and at 1 thread
(``--threads``); a worker always has one. With 1 worker the run collects in-process and already
uses the cores where the engines parallelise internally (torch's intra-op threads at N = 10⁴,
MuJoCo's thread pool for the 64 simulations). On a machine shared with other jobs, torch's
intra-op threads can be much slower than one thread, so compare rows of the same thread count.

    python benchmarks/scale.py [--repeats 5] [--workers 1 2] [--threads 2 1] [--tasks reach_9dof mountain_car]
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


def bench(task: str, episodes: int, variants: list[tuple[int, int]], repeats: int, algo: str) -> list[dict]:
    """Time each (workers, training-process threads) variant, interleaved iteration by iteration."""
    from pgpe_rl.train import _Run

    tmp = tempfile.mkdtemp(prefix="pgpe_scale_")
    threads0 = torch.get_num_threads()
    runs = {v: _Run(_cfg(task, episodes, v[0], algo), os.path.join(tmp, f"w{v[0]}t{v[1]}")) for v in variants}
    times = {v: {"collect": [], "update": []} for v in variants}
    startup, same = {}, True
    try:
        for it in range(repeats + 1):  # iteration 0: the workers start (timed apart), caches warm
            returns = {}
            for v, run in runs.items():
                torch.set_num_threads(v[1])
                t0 = time.perf_counter()
                batch = run.collect(it)
                t1 = time.perf_counter()
                run.update(batch.records)
                t2 = time.perf_counter()
                returns[v] = batch.returns
                if it == 0:
                    startup[v] = t1 - t0
                else:
                    times[v]["collect"].append(t1 - t0)
                    times[v]["update"].append(t2 - t1)
            first = returns[variants[0]]
            same = same and all(torch.equal(first, r) for r in returns.values())
    finally:
        torch.set_num_threads(threads0)
        for run in runs.values():
            run.close()
        shutil.rmtree(tmp, ignore_errors=True)
    rows = []
    for v in variants:
        c, u = statistics.median(times[v]["collect"]), statistics.median(times[v]["update"])
        it = statistics.median([a + b for a, b in zip(times[v]["collect"], times[v]["update"])])
        rows.append({"task": task, "N": episodes, "K": v[0], "threads": v[1], "startup": startup[v], "collect": c,
                     "update": u, "iteration": it, "same": same})
    one = {r["threads"]: r for r in rows if r["K"] == 1}
    for r in rows:  # against 1 worker with the same threads in the training process
        base = one.get(r["threads"], rows[0])
        r["speedup"] = base["iteration"] / r["iteration"]
        r["collect_speedup"] = base["collect"] / r["collect"]
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=5, help="timed iterations per run (after one warm-up)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    p.add_argument("--algo", default="pgpe_ob")
    p.add_argument("--threads", type=int, nargs="+", default=None,
                   help="torch threads of the training process to time each K with (default: its own "
                        "count and 1; each worker always has 1)")
    args = p.parse_args()
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    t0 = torch.get_num_threads()
    threads = args.threads or sorted({t0, 1}, reverse=True)
    variants = [(k, t) for k in args.workers for t in threads]
    print(f"{os.cpu_count()} CPUs; torch threads of the training process: {t0} (each worker: 1); algo={args.algo}; "
          f"medians of {args.repeats} iterations, interleaved; ratio = t(1 worker) / t(K workers), same threads")
    header = (f"{'task':<13} {'N':>6} {'workers':>7} {'threads':>7} {'start s':>8} {'collect s':>10} {'update s':>9} "
              f"{'iter s':>8} {'iter t1/tK':>10} {'collect t1/tK':>13} {'same bits':>9}")
    print(header)
    print("-" * len(header))
    for task in args.tasks:
        for r in bench(task, TASKS[task], variants, args.repeats, args.algo):
            print(f"{r['task']:<13} {r['N']:>6} {r['K']:>7} {r['threads']:>7} {r['startup']:>8.2f} {r['collect']:>10.3f} "
                  f"{r['update']:>9.3f} {r['iteration']:>8.3f} {r['speedup']:>10.2f} {r['collect_speedup']:>13.2f} "
                  f"{'yes' if r['same'] else 'NO':>9}")


if __name__ == "__main__":
    main()
