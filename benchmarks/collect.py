"""Episode-steps per second of pgpe_rl's collection path against a raw torch loop.

For the toy task (§3.4.1) and the mountain car (§4.3.2), N ∈ {10, 1000, 100000} parallel
episodes of T = 40 steps with one θ per episode, this times, in the same run and interleaved:

* ``raw``: a hand-written torch loop of the same dynamics, policy and features, which keeps the
  same trajectory (observations, actions, rewards) and computes the discounted returns;
* ``ours``: :func:`pgpe_rl.collectors.collect_linear` with its default engine (``"auto"``, i.e.
  the env's fused tensor loop for these tasks), records and non-finite check included;
* ``rollout``: the same call forced through TorchRL's ``env.rollout`` (``engine="rollout"``).

and prints ours/raw and rollout/raw (the target is ours/raw ≥ 0.5 for N ≥ 1000), and the cost
of TorchRL's per-step machinery, (t_rollout − t_ours)/T, in µs per batched step. Medians of
``--repeats`` interleaved timings; the machine is shared, so ratios are the meaningful numbers.

Where TorchRL's time goes (toy, this machine, timed one piece at a time, µs per batched step):

==========================================================  =========  ==========
piece                                                        N = 1000   N = 100000
==========================================================  =========  ==========
the transition itself (for scale)                                  26          480
``_step``'s TensorDict and done tensors                            15           50
``EnvBase.step`` (``_step_proc_data``, ``_complete_done``)         35           70
``step_and_maybe_reset`` (``step_mdp``, ``maybe_reset``)           20           75
the policy's TensorDict wrapper                                     3            4
``rollout``'s final stack along time (strided copy, 8 keys)        15         2200
==========================================================  =========  ==========

So ``env.rollout`` costs a fixed ≈ 0.1 ms per step, which dominates these cheap tasks at
N ≤ 1000, plus a dense stack along the time dimension, which at N = 10⁵ costs ~4× the toy's
physics. Neither can be configured away (``return_contiguous=False`` only defers the same stack
to the first read of each key). The fused engine keeps the env's transition and stacks time-major
(contiguous copies), returning views.

    python benchmarks/collect.py [--repeats 7] [--threads 1] [--horizon 40]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and benchmarks/mujoco.py would
# shadow the mujoco package (which torchrl imports): drop the folder.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import torch  # noqa: E402

from pgpe_rl.collectors import collect_linear  # noqa: E402
from pgpe_rl.envs import IdentityFeatures, MountainCarEnv, MountainCarKernels, ToyEnv  # noqa: E402

GAMMA = 0.95


def _discount(horizon: int) -> torch.Tensor:
    return GAMMA ** torch.arange(horizon, dtype=torch.float64).float()


def raw_toy(theta: torch.Tensor, horizon: int, gen: torch.Generator) -> torch.Tensor:
    """s' = s + a + ε, a = θ s, r = exp(−s²/2 − a²/2) + 1, written out in torch."""
    n = theta.shape[0]
    s = torch.randn((n, 1), generator=gen)
    obs, acts, rews = [s], [], []
    for _ in range(horizon):
        a = theta * s
        rews.append(torch.exp(-0.5 * s * s - 0.5 * a * a).squeeze(-1) + 1.0)
        s = (s + a + 0.5 * torch.randn((n, 1), generator=gen)).clamp(-100.0, 100.0)
        acts.append(a)
        obs.append(s)
    torch.stack(obs, 0).transpose(0, 1), torch.stack(acts, 0).transpose(0, 1)
    return torch.stack(rews, 0).transpose(0, 1) @ _discount(horizon)


_MC_CENTRES = torch.tensor(
    [[p, v] for p in (-1.2, -0.35, 0.5) for v in (-1.5, -0.5, 0.5, 1.5)], dtype=torch.float32
)


def raw_mountain_car(theta: torch.Tensor, horizon: int, gen: torch.Generator) -> torch.Tensor:
    """§4.3.2 dynamics, 12 kernels, a = θᵀφ(s), written out in torch."""
    n = theta.shape[0]
    x = torch.full((n,), -math.pi / 6)
    v = torch.zeros(n)
    mat = theta.unsqueeze(-1)  # [n, 12, 1]
    obs, acts, rews = [torch.stack([x, v], -1)], [], []
    for _ in range(horizon):
        s = obs[-1]
        phi = torch.exp(-(s.unsqueeze(-2) - _MC_CENTRES).square().sum(-1) / 2.0)
        a = torch.bmm(phi.unsqueeze(1), mat).squeeze(1)
        f = a[:, 0].clamp(-0.3, 0.3)
        v = (v + (-9.8 * 0.2 * torch.cos(3 * x) + f / 0.2 - 0.3 * v) * 0.1).clamp(-1.5, 1.5)
        x = (x + v * 0.1).clamp(-1.2, 0.5)
        v = torch.where((x <= -1.2) & (v < 0), torch.zeros_like(v), v)
        rews.append(torch.where(x >= 0.45, 1.0, -1.0))
        acts.append(a)
        obs.append(torch.stack([x, v], -1))
    torch.stack(obs, 0).transpose(0, 1), torch.stack(acts, 0).transpose(0, 1)
    return torch.stack(rews, 0).transpose(0, 1) @ _discount(horizon)


def _time(fn: Callable[[], object], min_seconds: float = 0.05) -> float:
    """Seconds per call, calling ``fn`` until ``min_seconds`` have passed."""
    calls, start = 0, time.perf_counter()
    while True:
        fn()
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            return elapsed / calls


def bench(task: str, n: int, horizon: int, repeats: int) -> dict[str, float]:
    gen = torch.Generator().manual_seed(0)
    if task == "toy":
        env, features, raw = ToyEnv(n, seed=0), IdentityFeatures(1), raw_toy
        theta = -2.0 * torch.rand((n, 1), generator=gen)
    else:
        env, features, raw = MountainCarEnv(n, seed=0), MountainCarKernels(), raw_mountain_car
        theta = torch.randn((n, 12), generator=gen)

    def ours() -> object:
        return collect_linear(env, features, theta, horizon=horizon, gamma=GAMMA)

    def rollout() -> object:
        return collect_linear(env, features, theta, horizon=horizon, gamma=GAMMA, engine="rollout")

    def raw_call() -> object:
        return raw(theta, horizon, gen)

    for fn in (raw_call, ours, rollout):  # warm-up
        fn()
    times: dict[str, list[float]] = {"raw": [], "ours": [], "rollout": []}
    for _ in range(repeats):
        times["raw"].append(_time(raw_call))
        times["ours"].append(_time(ours))
        times["rollout"].append(_time(rollout))
    steps = n * horizon
    return {name: steps / statistics.median(ts) for name, ts in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--horizon", type=int, default=40)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 1000, 100000])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), T = {args.horizon}, "
        f"median of {args.repeats}; episode-steps per second"
    )
    print(
        f"{'task':<13}{'N':>8}{'raw':>11}{'ours':>11}{'rollout':>11}{'ours/raw':>10}"
        f"{'rollout/raw':>13}{'torchrl us/step':>17}"
    )
    for task in ("toy", "mountain_car"):
        for n in args.sizes:
            r = bench(task, n, args.horizon, args.repeats)
            overhead_us = (n / r["rollout"] - n / r["ours"]) * 1e6
            print(
                f"{task:<13}{n:>8}{r['raw']:>11.3g}{r['ours']:>11.3g}{r['rollout']:>11.3g}"
                f"{r['ours'] / r['raw']:>10.2f}{r['rollout'] / r['raw']:>13.2f}"
                f"{overhead_us:>17.0f}"
            )


if __name__ == "__main__":
    main()
