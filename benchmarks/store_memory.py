"""Memory of the replay store (:class:`pgpe_rl.data.EpisodeStore`) with and without trajectories.

For R records (10⁵ by default) of the 9-DoF reach's shapes (thesis §4.3.3): d = 162 (φ(s) = s
with 18 observations, 9 actions), T = 100, PGPE records as :func:`pgpe_rl.collectors.linear_batch`
builds them (θ, η′, τ′, return, log q in float64, the iteration in int64; the trajectory's
observation ``[T, 18]``, action ``[T, 9]`` and reward ``[T]`` in the env's float32). The store is
filled through ``add`` in iterations of N records with window K = R/N, so its storage holds
exactly R records. Prints, for ``keep_trajectories`` true and false, the bytes of the store's
tensors, the bytes per record, the formula's bytes and the growth of the process' resident memory
while filling (which also counts the transient records of one iteration). With ``--memmap DIR``
the store lives in memory-mapped files under DIR instead (``memmap_dir``).

    python benchmarks/store_memory.py [--records 100000] [--per-iteration 1000] [--memmap DIR]
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import tempfile
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and benchmarks/mujoco.py would
# shadow the mujoco package that torchrl imports.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from pgpe_rl.data import EpisodeStore  # noqa: E402

D, T, OBS, ACT = 162, 100, 18, 9


def resident_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def iteration_records(it: int, n: int) -> TensorDict:
    g = torch.Generator().manual_seed(it)
    f64 = dict(dtype=torch.float64)
    return TensorDict(
        {
            "theta": torch.randn(n, D, generator=g, **f64),
            "return": torch.randn(n, generator=g, **f64),
            "sample_log_prob": torch.randn(n, generator=g, **f64),
            "sampler_eta": torch.zeros(n, D, **f64),
            "sampler_tau": torch.ones(n, D, **f64),
            "iteration": torch.full((n,), it, dtype=torch.int64),
            "trajectory": TensorDict(
                {
                    "observation": torch.randn(n, T, OBS, generator=g),
                    "action": torch.randn(n, T, ACT, generator=g),
                    "reward": torch.randn(n, T, generator=g),
                },
                batch_size=(n,),
            ),
        },
        batch_size=(n,),
    )


def measure(records: int, per_iteration: int, keep: bool, memmap_dir: str | None) -> dict:
    gc.collect()
    rss0 = resident_bytes()
    store = EpisodeStore(records // per_iteration, theta_dim=D, keep_trajectories=keep, memmap_dir=memmap_dir)
    for it in range(records // per_iteration):
        store.add(iteration_records(it, per_iteration))
    assert len(store) == records, len(store)
    rss = resident_bytes() - rss0
    nbytes = store.nbytes
    formula = 8 * (3 * D + 3) + (4 * T * (OBS + ACT + 1) if keep else 0)
    del store
    gc.collect()
    return {"nbytes": nbytes, "per_record": nbytes / records, "formula": formula, "rss": rss}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--records", type=int, default=100_000)
    ap.add_argument("--per-iteration", type=int, default=1000)
    ap.add_argument("--memmap", default=None, help="a directory: the store in memory-mapped files there")
    args = ap.parse_args()
    if args.records % args.per_iteration:
        ap.error("--records must be a multiple of --per-iteration")
    where = "memory-mapped files" if args.memmap else "memory"
    print(f"{args.records} records, d = {D}, T = {T}, observation {OBS}, action {ACT}; storage in {where}")
    print(f"{'keep_trajectories':>18} {'store bytes':>14} {'GB':>7} {'bytes/record':>13} {'formula':>8} {'RSS growth GB':>14}")
    rows = {}
    for keep in (True, False):
        if args.memmap:
            os.makedirs(args.memmap, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=args.memmap) as scratch:
                r = rows[keep] = measure(args.records, args.per_iteration, keep, scratch)
        else:
            r = rows[keep] = measure(args.records, args.per_iteration, keep, None)
        print(f"{str(keep):>18} {r['nbytes']:>14,} {r['nbytes'] / 1e9:>7.3f} {r['per_record']:>13,.0f} "
              f"{r['formula']:>8,} {r['rss'] / 1e9:>14.3f}")
    print(f"with / without trajectories: {rows[True]['nbytes'] / rows[False]['nbytes']:.2f}x")


if __name__ == "__main__":
    main()
