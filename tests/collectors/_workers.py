"""Helpers of the parallel-collection tests: picklable env factories (workers import this module
by name) and a census of this process' descendants, to show no worker outlives a test."""

from __future__ import annotations

import os
import time

import torch

from pgpe_rl.envs import IdentityFeatures, MountainCarEnv, MountainCarKernels, ToyEnv

__all__ = [
    "blocking_task_env",
    "blocking_toy",
    "descendants",
    "describe",
    "identity",
    "kernels",
    "kill_first_blocked",
    "mountain_car",
    "theta_for",
    "toy",
    "wait_for_no_descendants",
    "wait_for_pid_file",
]


def toy(num_envs: int) -> ToyEnv:
    return ToyEnv(num_envs, seed=0)


def mountain_car(num_envs: int) -> MountainCarEnv:
    return MountainCarEnv(num_envs, seed=0)


def identity(env) -> IdentityFeatures:
    return IdentityFeatures(env.full_observation_spec["observation"].shape[-1])


def kernels(env) -> MountainCarKernels:
    return MountainCarKernels()


class BlockingToy(ToyEnv):
    """The toy task (same draws), whose rollouts wait while ``<flag_dir>/arm`` exists.

    On entering a blocked rollout it writes ``<flag_dir>/pid<pid>``: the test then knows that this
    worker is in the middle of a collection, kills it, and removes ``arm`` to release the others.
    """

    def __init__(self, flag_dir: str, num_envs: int) -> None:
        super().__init__(num_envs, seed=0)
        self.flag_dir = flag_dir

    def fused_rollout(self, max_steps, actor):
        arm = os.path.join(self.flag_dir, "arm")
        if os.path.exists(arm):
            with open(os.path.join(self.flag_dir, f"pid{os.getpid()}"), "w"):
                pass
            deadline = time.monotonic() + 120.0  # never hang a test run for good
            while os.path.exists(arm) and time.monotonic() < deadline:
                time.sleep(0.02)
        return super().fused_rollout(max_steps, actor)


def blocking_toy(flag_dir: str, num_envs: int) -> BlockingToy:
    return BlockingToy(flag_dir, num_envs)


def wait_for_pid_file(flag_dir: str, timeout: float = 300.0) -> int:
    """The pid of the first worker that entered a blocked rollout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        names = [f for f in os.listdir(flag_dir) if f.startswith("pid")]
        if names:
            return int(sorted(names)[0][3:])
        time.sleep(0.02)
    raise TimeoutError("no worker entered the blocked rollout")


def _is_resource_tracker(pid: str) -> bool:
    """multiprocessing's resource tracker: started with the first spawned process, it lives as
    long as this process (by design), so it is not a worker left behind."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return b"multiprocessing.resource_tracker" in f.read()
    except OSError:
        return False


def descendants(pid: int | None = None) -> set[int]:
    """Live descendants of ``pid`` (this process by default), from /proc (zombies excluded)."""
    pid = os.getpid() if pid is None else pid
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        state, ppid = fields[0], int(fields[1])
        if state != "Z" and not _is_resource_tracker(entry):
            children.setdefault(ppid, []).append(int(entry))
    out, todo = set(), [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def wait_for_no_descendants(before: set[int], timeout: float = 60.0) -> set[int]:
    """Descendants not in ``before`` still alive after waiting up to ``timeout`` s for them to exit."""
    deadline = time.monotonic() + timeout
    while True:
        left = descendants() - before
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.1)


def describe(pids: set[int]) -> list[str]:
    """``pid: command line`` of each process, for an assertion message."""
    out = []
    for pid in sorted(pids):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmdline = f.read().replace(b"\0", b" ").decode(errors="replace")
            out.append(f"{pid}: {cmdline[:200]}")
        except OSError:
            out.append(f"{pid}: (gone)")
    return out


def theta_for(m: int, n: int, d: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(m, n, d, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def blocking_task_env(cfg_env, num_envs: int) -> BlockingToy:
    """``pgpe_rl.train.build_env``'s signature: the toy task of ``cfg_env``, blocking (as
    :class:`BlockingToy`) while ``$PGPE_RL_TEST_FLAG_DIR/arm`` exists. Workers spawned after the
    variable is set see it."""
    assert cfg_env.name == "toy", cfg_env.name
    return BlockingToy(os.environ["PGPE_RL_TEST_FLAG_DIR"], num_envs)


def kill_first_blocked(flag_dir: str, killed: list[int]) -> None:
    """SIGKILL the first worker that entered a blocked rollout, then release the others."""
    import signal

    pid = wait_for_pid_file(flag_dir)
    os.kill(pid, signal.SIGKILL)
    killed.append(pid)
    os.unlink(os.path.join(flag_dir, "arm"))


def start_killer(flag_dir: str):
    """Arm the blocking toy envs of ``flag_dir`` and start a thread that SIGKILLs the first worker
    to block (:func:`kill_first_blocked`). Returns ``(thread, killed pids)``."""
    import threading

    open(os.path.join(flag_dir, "arm"), "w").close()
    killed: list[int] = []
    killer = threading.Thread(target=kill_first_blocked, args=(flag_dir, killed))
    killer.start()
    return killer, killed
