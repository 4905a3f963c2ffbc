"""Env-steps per second of HumanoidReachEnv against a raw mujoco.batch.Batch loop, same run.

    python benchmarks/mujoco.py [--task reach-9dof] [--repeats 3]

Both sides run the task's model with the same thread count, the same physics (CONTROL_SUBSTEPS
substeps per control step) and the same closed-loop linear policy a = Θᵀs, computed in float64
numpy on both sides, so that they integrate the same motions bit for bit (checked):

* raw: a numpy loop over ``Batch``: read qpos/qvel, s = (q, q̇·period), ctrl = clip(centre +
  s @ Θ), ``step(nstep)``;
* ours: ``env.rollout(T, policy)`` (what a collector does), which adds the TensorDict and spec
  bookkeeping, the control-cost record, the hand position (a forward-kinematics pass), the
  stability checks and the state snapshot.

The policy is numpy on both sides because a float64 torch matmul [N, 2k] @ [2k, k] took about
3 ms here with torch's 2 intra-op threads (7 us in float32): it would swamp the env.

Prints steps/s of each (the median of ``--repeats`` interleaved measurements), ours/raw, and
the overhead per batched step in microseconds. Timings are noisy on shared machines; the ratio
is measured within one run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and this file, named mujoco.py,
# would shadow the mujoco package: put the repository root there instead.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from mujoco import batch as mjbatch  # noqa: E402

from pgpe_rl.envs.humanoid import (  # noqa: E402
    CONTROL_PERIOD,
    CONTROL_SUBSTEPS,
    TASKS,
    HumanoidReachEnv,
)


def raw_loop(env: HumanoidReachEnv, theta: np.ndarray, steps: int) -> tuple[float, np.ndarray]:
    """Seconds for ``steps`` closed-loop control steps of a bare Batch on the env's model, and
    the final joint angles."""
    sims = mjbatch.Batch(env.model, env.num_envs, env.sims.nthread)
    qpos, qvel, ctrl = sims.bind("qpos"), sims.bind("qvel"), sims.bind("ctrl")
    qadr = [env.model.joint(n).qposadr[0] for n in env.task.joints]
    dadr = [env.model.joint(n).dofadr[0] for n in env.task.joints]
    act = [env.model.actuator(n).id for n in env.task.joints]
    sims.reset()
    start = time.perf_counter()
    for _ in range(steps):
        s = np.concatenate([qpos[:, qadr], qvel[:, dadr] * CONTROL_PERIOD], axis=1)
        ctrl[:, act] = np.clip(s @ theta + env.action_origin, env.joint_low, env.joint_high)
        sims.step(nstep=CONTROL_SUBSTEPS)
    return time.perf_counter() - start, qpos.copy()


def ours(env: HumanoidReachEnv, theta: np.ndarray, steps: int) -> tuple[float, np.ndarray]:
    """Seconds for ``steps`` control steps of ``env.rollout`` with the linear policy, and the
    final joint angles."""

    def policy(td):
        return td.set("action", torch.from_numpy(td["observation"].numpy() @ theta))

    start = time.perf_counter()
    env.rollout(steps, policy, break_when_any_done=False)
    return time.perf_counter() - start, env.qpos()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="reach-9dof", choices=sorted(TASKS))
    parser.add_argument("--sizes", type=int, nargs="+", default=[3, 64, 1024])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--env-steps", type=float, default=4e4, help="env-steps per measurement")
    args = parser.parse_args()

    torch.manual_seed(0)
    print(f"task {args.task}, {CONTROL_SUBSTEPS} substeps per step, {os.cpu_count()} CPUs, "
          f"mujoco {mujoco.__version__}, torch {torch.__version__}")
    print(f"{'N':>6} {'threads':>7} {'raw steps/s':>12} {'ours steps/s':>13} {'ours/raw':>8} "
          f"{'overhead us/step':>16}")
    for n in args.sizes:
        env = HumanoidReachEnv(args.task, n, dtype=torch.float64)
        k = len(env.task.joints)
        # a small random Θ: the arms move but the joints do not sit at their torque limits
        theta = 0.3 * torch.randn(2 * k, k, dtype=torch.float64).numpy()
        steps = max(20, int(args.env_steps / n))
        _, raw_q = raw_loop(env, theta, steps)  # also the warm-up
        _, ours_q = ours(env, theta, steps)
        if not np.array_equal(raw_q, ours_q):
            raise SystemExit(f"N={n}: the two loops simulated different motions")
        t_raw, t_ours = [], []
        for _ in range(args.repeats):
            t_raw.append(raw_loop(env, theta, steps)[0])
            t_ours.append(ours(env, theta, steps)[0])
        raw_s, ours_s = statistics.median(t_raw), statistics.median(t_ours)
        overhead_us = (ours_s - raw_s) / steps * 1e6
        print(f"{n:>6} {env.sims.nthread:>7} {n * steps / raw_s:>12.0f} "
              f"{n * steps / ours_s:>13.0f} {raw_s / ours_s:>8.2f} {overhead_us:>16.0f}")


if __name__ == "__main__":
    main()
