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

``--gym`` times instead the path of every other env, TorchRL's collectors
(:class:`pgpe_rl.collectors.EpisodeCollector` over :func:`pgpe_rl.envs.make_gym_env`, in
process), on a Gymnasium MuJoCo task (Hopper-v5 by default, E = 100 parallel episodes =
``trials=10 episodes=10``, T = 1000), against a bare ``gymnasium.vector.SyncVectorEnv`` loop of
the same linear policy a = clip(Θᵀ[s; 1]) that stops when every episode has ended, in the same
run, interleaved, same seeds (the returns of the two are checked equal). Three regimes of θ:
``tau0`` (θ ~ N(0, 1), a default run's first iteration: episodes of a few steps), ``zero``
(θ = 0: ~150 steps) and ``full`` (θ = 0 with ``terminate_when_unhealthy=False``: all T steps).
Then peak memory (summed RSS and PSS of the process and its children, sampled every 0.1 s, each
path in a fresh process) and s/iteration at T steps of the ``full`` regime: the old path,
torchrl's ``GymEnv(id, num_envs=n)`` as ``pgpe_rl/train.py`` built it (an ``AsyncVectorEnv``, one
spawned process per episode, stepped by ``env.rollout``), at ``--old-processes`` (10) processes
only, extrapolated to E linearly in the processes (100 processes would take the shared machine's
memory), and the new in-process path at 10 and at E.

    python benchmarks/collect.py --gym [--gym-env Hopper-v5] [--episodes 100] [--gym-repeats 3]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import threading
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


# --------------------------------------------------------------------- Gymnasium tasks (--gym)
def bare_gym_loop(env_id: str, theta, horizon: int, seed: int, gamma: float, **make_kwargs):
    """The same policy on ``gymnasium.vector.SyncVectorEnv`` (Gymnasium's own in-process vector
    env, autoreset on), stopped once every episode has ended: (returns [E], episode-steps)."""
    import gymnasium as gym
    import numpy as np

    e = theta.shape[0]
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(env_id, **make_kwargs)] * e)
    obs, _ = envs.reset(seed=seed)
    low, high = envs.single_action_space.low, envs.single_action_space.high
    k = low.shape[0]
    w = theta.reshape(e, -1, k)
    alive, ret, steps = np.ones(e, dtype=bool), np.zeros(e), 0
    for t in range(horizon):
        phi = np.concatenate([obs.astype(np.float64), np.ones((e, 1))], axis=1)
        a = np.clip(np.einsum("el,elk->ek", phi, w), low, high).astype(envs.single_action_space.dtype)
        obs, r, terminated, truncated, _ = envs.step(a)
        ret += np.where(alive, gamma**t * r, 0.0)
        steps += int(alive.sum())
        alive &= ~(terminated | truncated)
        if not alive.any():
            break
    envs.close()
    return ret, steps


def _gym_regime(regime: str, e: int, d: int) -> tuple[torch.Tensor, dict]:
    gen = torch.Generator().manual_seed(0)
    if regime == "tau0":
        return torch.randn((e, d), generator=gen, dtype=torch.float64), {}
    if regime == "zero":
        return torch.zeros((e, d), dtype=torch.float64), {}
    return torch.zeros((e, d), dtype=torch.float64), {"terminate_when_unhealthy": False}


def gym_throughput(env_id: str, episodes: int, horizon: int, repeats: int, regimes: list[str]) -> None:
    from pgpe_rl.collectors import EpisodeCollector, episode_policy
    from pgpe_rl.envs import IdentityBiasFeatures, make_gym_env

    label = " (trials=10 episodes=10)" if episodes == 100 else ""
    print(f"\n{env_id}, E = {episodes} episodes{label}, T = {horizon}, median of {repeats}; "
          "ours = EpisodeCollector (torchrl Collector, in process), bare = gymnasium SyncVectorEnv loop")
    print(f"{'regime':<8}{'steps':>8}{'ours s/it':>11}{'bare s/it':>11}{'ours steps/s':>14}{'bare/ours time':>16}{'max |ΔR|':>10}")
    for regime in regimes:
        probe = make_gym_env(env_id, 1)
        obs_dim = probe.observation_spec["observation"].shape[-1]
        k = probe.action_spec.shape[-1]
        probe.close()
        theta, make_kwargs = _gym_regime(regime, episodes, (obs_dim + 1) * k)
        env = make_gym_env(env_id, episodes, seed=0, **make_kwargs)
        policy = episode_policy(env, IdentityBiasFeatures(obs_dim), episodes)
        ours_t, bare_t, steps, worst = [], [], 0, 0.0
        with EpisodeCollector(env, policy, horizon=horizon) as collector:
            for _ in range(repeats):
                env.set_seed(0)  # the same episodes every time (slot i: seed i), as the bare loop
                start = time.perf_counter()
                batch = collector.collect(theta, gamma=1.0)
                ours_t.append(time.perf_counter() - start)
                start = time.perf_counter()
                ret, steps = bare_gym_loop(env_id, theta.numpy(), horizon, 0, 1.0, **make_kwargs)
                bare_t.append(time.perf_counter() - start)
                assert int(batch.records["length"].sum()) == steps, "the two loops ran different episodes"
                worst = max(worst, float((batch.returns - torch.from_numpy(ret)).abs().max()))
        env.close()
        o, b = statistics.median(ours_t), statistics.median(bare_t)
        print(f"{regime:<8}{steps:>8}{o:>11.3f}{b:>11.3f}{steps / o:>14.0f}{b / o:>16.2f}{worst:>10.1e}")


def _tree(pid: int) -> list[int]:
    """pid and its live descendants, from /proc."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if fields[0] != "Z":
                children.setdefault(int(fields[1]), []).append(int(entry))
    out, todo = [pid], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _memory(pids: list[int]) -> tuple[int, int]:
    """(Σ RSS, Σ PSS) in bytes; PSS shares each page among the processes mapping it."""
    rss = pss = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/smaps_rollup") as f:
                for line in f:
                    if line.startswith("Rss:"):
                        rss += int(line.split()[1]) * 1024
                    elif line.startswith("Pss:"):
                        pss += int(line.split()[1]) * 1024
        except OSError:
            pass
    return rss, pss


class _PeakMemory(threading.Thread):
    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.stop, self.peak_rss, self.peak_pss, self.processes = threading.Event(), 0, 0, 1

    def run(self) -> None:
        while not self.stop.is_set():
            pids = _tree(os.getpid())
            rss, pss = _memory(pids)
            self.peak_rss, self.peak_pss = max(self.peak_rss, rss), max(self.peak_pss, pss)
            self.processes = max(self.processes, len(pids))
            time.sleep(0.1)


def gym_measure(path: str, env_id: str, n: int, horizon: int) -> None:
    """One path in this (fresh) process: build, one collection of T steps, peak memory; prints JSON."""
    sampler = _PeakMemory()
    sampler.start()
    start = time.perf_counter()
    from pgpe_rl.collectors import EpisodeCollector, episode_policy
    from pgpe_rl.envs import IdentityBiasFeatures, make_gym_env

    kwargs = {"terminate_when_unhealthy": False}
    probe = make_gym_env(env_id, 1)
    obs_dim, k = probe.observation_spec["observation"].shape[-1], probe.action_spec.shape[-1]
    probe.close()
    theta = torch.zeros((n, (obs_dim + 1) * k), dtype=torch.float64)
    if path == "old":
        from torchrl.envs import GymEnv

        env = GymEnv(env_id, num_envs=n, **kwargs)  # pgpe_rl/train.py's build_env before issue 13
        policy = episode_policy(env, IdentityBiasFeatures(obs_dim), n)
        policy.set_theta(theta)
        built = time.perf_counter()
        env.rollout(horizon, policy, break_when_any_done=False)  # collect_linear's engine="rollout"
        steps = n * horizon
        env.close()
    else:
        env = make_gym_env(env_id, n, seed=0, **kwargs)
        policy = episode_policy(env, IdentityBiasFeatures(obs_dim), n)
        collector = EpisodeCollector(env, policy, horizon=horizon)
        built = time.perf_counter()
        steps = int(collector.collect(theta, gamma=1.0).records["length"].sum())
        collector.shutdown()
        env.close()
    done = time.perf_counter()
    time.sleep(0.25)
    sampler.stop.set()
    sampler.join()
    print(json.dumps({"path": path, "n": n, "steps": steps, "build_s": built - start, "collect_s": done - built,
                      "rss": sampler.peak_rss, "pss": sampler.peak_pss, "processes": sampler.processes}))


def gym_memory(env_id: str, episodes: int, old_processes: int, horizon: int) -> None:
    def child(path: str, n: int) -> dict:
        out = subprocess.run([sys.executable, os.path.abspath(__file__), "--measure", path, "--gym-env", env_id,
                              "--episodes", str(n), "--gym-horizon", str(horizon)],
                             capture_output=True, text=True, check=True, timeout=3600)
        return json.loads(out.stdout.strip().splitlines()[-1])

    rows = [child("old", old_processes), child("new", old_processes), child("new", episodes)]
    gib = 2.0**30
    print(f"\npeak memory and s/iteration, {env_id}, T = {horizon} steps each (terminate_when_unhealthy=False), one process per path")
    print(f"{'path':<34}{'processes':>10}{'RSS GiB':>9}{'PSS GiB':>9}{'build s':>9}{'s/iter':>8}{'steps/s':>9}")
    for r in rows:
        name = f"old GymEnv(num_envs={r['n']})" if r["path"] == "old" else f"new make_gym_env({r['n']})"
        print(f"{name:<34}{r['processes']:>10}{r['rss'] / gib:>9.2f}{r['pss'] / gib:>9.2f}{r['build_s']:>9.1f}"
              f"{r['collect_s']:>8.2f}{r['steps'] / r['collect_s']:>9.0f}")
    old, small = rows[0], rows[1]
    per_process = (old["pss"] - small["pss"]) / old_processes  # each sub-env process, above one process' cost
    extrapolated = small["pss"] + per_process * episodes
    print(f"old path at {episodes} processes, extrapolated (PSS): {small['pss'] / gib:.2f} + {episodes} × "
          f"{per_process / gib:.3f} = {extrapolated / gib:.1f} GiB; new path at {episodes}: {rows[2]['pss'] / gib:.2f} GiB "
          f"(ratio {extrapolated / rows[2]['pss']:.0f}x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--horizon", type=int, default=40)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 1000, 100000])
    parser.add_argument("--gym", action="store_true", help="time the Gymnasium path instead (module docstring)")
    parser.add_argument("--gym-env", default="Hopper-v5")
    parser.add_argument("--episodes", type=int, default=100, help="E = trials·episodes (10·10)")
    parser.add_argument("--gym-horizon", type=int, default=1000)
    parser.add_argument("--gym-repeats", type=int, default=3)
    parser.add_argument("--regimes", nargs="+", default=["tau0", "zero", "full"], choices=["tau0", "zero", "full"])
    parser.add_argument("--old-processes", type=int, default=10, help="processes of the old path (extrapolated to E)")
    parser.add_argument("--skip-memory", action="store_true")
    parser.add_argument("--measure", choices=["old", "new"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.measure:
        gym_measure(args.measure, args.gym_env, args.episodes, args.gym_horizon)
        return
    if args.gym:
        print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s); the machine is shared: compare ratios")
        gym_throughput(args.gym_env, args.episodes, args.gym_horizon, args.gym_repeats, args.regimes)
        if not args.skip_memory:
            gym_memory(args.gym_env, args.episodes, args.old_processes, args.gym_horizon)
        return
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
