"""Parallel collection: one iteration's episodes split into shards and run by K workers.

The flat batch of a collection (the prod(B)·N episodes, trial-major, ``docs/DESIGN.md``) is cut
into S contiguous **shards** (sizes differ by at most one); worker w of K runs a contiguous group
of shards, each on its own env of exactly that shard's size. Everything random inside a rollout
is drawn per shard: shard s of S runs its env with its own seed (and, for the Gaussian policy,
its own action-noise generator), given by the caller for every call. θ is drawn by the caller
(the master), once, for the whole batch. So the draws, and the bits of every trajectory, depend
on S and never on K or on the backend: with the same S, one worker and eight workers return the
same tensors (``tests/collectors/test_parallel.py``). Without random draws inside the rollout
(mountain car, the reach tasks: θ is the only randomness of a PGPE iteration) S does not matter
either, because each episode's arithmetic does not depend on how many episodes share its batch.

Each worker returns its shards' rollouts (TorchRL's layout, ``[E_w, T]``); the master
concatenates them in episode order and finishes them exactly as the in-process collectors do
(:func:`~pgpe_rl.collectors.episodes.linear_batch`: the non-finite check, returns, records).
A collection returns all of its episodes or raises: nothing partial reaches the caller, so
nothing partial reaches the replay store.

Backends (the engines, not ours):

* ``"serial"``: the shards one after another in this process (K = 1, S > 1; for checking that
  a split does not change the bits, and the in-process reference of the other two);
* ``"local"``: TorchRL's :class:`~torchrl.envs.ParallelEnv`, one process per worker. Each
  worker's :class:`ShardEnv` is an ``EnvBase`` whose one ``step`` is one collection of its
  shards, so an iteration costs one round trip per worker instead of one per time step, and
  the workers run the fused tensor loop of our tasks (``pgpe_rl.envs.BatchedTaskEnv``).
  ParallelEnv's shared buffers need shapes fixed by the specs, and the episode dimension varies
  between workers and kinds, so it runs with ``use_buffers=False``: whole (consolidated)
  TensorDicts through its pipes. (The buffered mode would also have the master spin-poll
  a core for the whole rollout.);
* ``"ray"``: one Ray actor per worker (``pip install 'pgpe_rl[ray]'``), on a local instance or
  a cluster (``ray.init(address=...)``).

A worker that dies (its process killed, its actor lost) makes the collection retry with fresh
workers, ``retries`` times, on the same inputs and seeds (so a retried iteration is bit-identical
to an undisturbed one); then :class:`WorkerDiedError`. An exception raised inside a worker (an
unstable simulation, a wrong shape) is raised in the master, with a note naming the worker and
its episodes.
"""

from __future__ import annotations

import base64
import functools
import logging
import math
import multiprocessing
import os
import pickle
import signal
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import LazyStackedTensorDict, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from pgpe_rl.collectors.episodes import (
    Engine,
    EpisodeBatch,
    gaussian_batch,
    linear_batch,
    rollout_fixed_horizon,
)
from pgpe_rl.policies import GaussianPolicy, LinearPolicy

__all__ = [
    "BACKENDS",
    "CollectionKind",
    "ShardEnv",
    "ShardPlan",
    "ShardWorker",
    "ShardedCollector",
    "WorkerDiedError",
]

log = logging.getLogger(__name__)

BACKENDS = ("serial", "local", "ray")
Backend = Literal["serial", "local", "ray"]


class WorkerDiedError(RuntimeError):
    """A collection worker died and the retries are spent; the iteration was not collected."""


# ---------------------------------------------------------------------------- the split
@dataclass(frozen=True)
class ShardPlan:
    """E episodes in S contiguous shards, the shards in K contiguous groups (one per worker).

    Sizes differ by at most one, the larger first (``divmod``), for shards and for groups.
    """

    episodes: int
    shards: int
    workers: int

    def __post_init__(self) -> None:
        if not 1 <= self.workers <= self.shards <= self.episodes:
            raise ValueError(
                f"need 1 ≤ workers ≤ shards ≤ episodes; got workers={self.workers}, "
                f"shards={self.shards}, episodes={self.episodes}"
            )

    @staticmethod
    def _split(total: int, parts: int) -> list[tuple[int, int]]:
        q, r = divmod(total, parts)
        out, start = [], 0
        for i in range(parts):
            stop = start + q + (i < r)
            out.append((start, stop))
            start = stop
        return out

    def shard_bounds(self) -> list[tuple[int, int]]:
        """(start, stop) of every shard in the flat batch."""
        return self._split(self.episodes, self.shards)

    def worker_shards(self, worker: int) -> range:
        """The shards worker ``worker`` runs."""
        return range(*self._split(self.shards, self.workers)[worker])

    def worker_bounds(self, worker: int) -> tuple[int, int]:
        """(start, stop) of the episodes worker ``worker`` runs."""
        shards = self.worker_shards(worker)
        bounds = self.shard_bounds()
        return bounds[shards.start][0], bounds[shards.stop - 1][1]


@dataclass(frozen=True)
class CollectionKind:
    """One kind of collection the workers serve (the training rollout, an evaluation).

    Attributes:
        family: ``"linear"`` (a deterministic policy with one θ per episode, PGPE) or
            ``"gaussian"`` (the Gaussian policy of the REINFORCE family).
        episodes: the flat batch of one call, prod(B)·N.
        horizon: T.
        policy: for ``"linear"``, a picklable factory ``(φ, k) -> policy`` of a policy with
            ``set_theta``/``act`` (``LinearPolicy``, ``MLPPolicy``); ``None``: ``LinearPolicy``.
        engine: see :func:`~pgpe_rl.collectors.rollout_fixed_horizon`.
    """

    family: Literal["linear", "gaussian"]
    episodes: int
    horizon: int
    policy: Callable[[nn.Module, int], TensorDictModuleBase] | None = None
    engine: Engine = "auto"


# ---------------------------------------------------------------------------- worker side
class ShardWorker:
    """What worker ``index`` of ``workers`` runs: its shards of every kind, each on its own env.

    Picklable until first used: the envs, feature maps and policies are built lazily, in the
    process that runs the worker.

    Args:
        make_env: picklable ``num_envs -> EnvBase`` with batch ``[num_envs]``.
        make_features: picklable ``env -> φ`` (an ``nn.Module`` with ``out_features``).
        kinds: the collections served, by name.
        shards, workers, index: S, K and this worker's index.
    """

    def __init__(
        self,
        make_env: Callable[[int], EnvBase],
        make_features: Callable[[EnvBase], nn.Module],
        kinds: dict[str, CollectionKind],
        *,
        shards: int,
        workers: int,
        index: int,
    ) -> None:
        self.make_env = make_env
        self.make_features = make_features
        self.kinds = dict(kinds)
        self.shards, self.workers, self.index = shards, workers, index
        self.plans = {name: ShardPlan(kind.episodes, shards, workers) for name, kind in self.kinds.items()}
        self._envs: dict[tuple[str, int], EnvBase] = {}
        self._features: dict[str, nn.Module] = {}
        self._policies: dict[str, TensorDictModuleBase] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state.update(_envs={}, _features={}, _policies={})  # rebuilt where the worker runs
        return state

    def describe(self, kind: str) -> str:
        plan = self.plans[kind]
        shards = plan.worker_shards(self.index)
        start, stop = plan.worker_bounds(self.index)
        return (
            f"collection worker {self.index} of {self.workers} ({kind!r}: shards {shards.start}..{shards.stop - 1} "
            f"of {self.shards}, episodes {start}..{stop - 1} of the flat batch of {plan.episodes})"
        )

    def _env(self, kind: str, shard: int, size: int) -> EnvBase:
        env = self._envs.get((kind, shard))
        if env is None:
            env = self._envs[(kind, shard)] = self.make_env(size)
            if kind not in self._features:
                self._features[kind] = self.make_features(env)
        return env

    def _linear_policy(self, kind: str, env: EnvBase) -> TensorDictModuleBase:
        policy = self._policies.get(kind)
        if policy is None:
            k = int(env.full_action_spec["action"].shape[-1])
            factory = self.kinds[kind].policy
            features = self._features[kind]
            policy = LinearPolicy(features, action_dim=k) if factory is None else factory(features, k)
            self._policies[kind] = policy
        return policy

    def run(self, kind: str, inputs: TensorDictBase, seeds: torch.Tensor) -> TensorDict:
        """Roll out this worker's shards of ``kind``; returns their rollouts ``[E_w, T]``, in order.

        Args:
            kind: a name of ``kinds``.
            inputs: per-episode entries of this worker's E_w episodes: ``"theta"`` ``[E_w, d]``
                (``"linear"``), or ``"mu"`` ``[E_w, ℓ, k]`` and ``"sigma"`` ``[E_w, k]``
                (``"gaussian"``: each episode carries its trial's (M, σ)).
            seeds: ``[S_w, 2]`` int64, per shard of this worker: the env's seed and the seed of
                the action noise (unused by ``"linear"``).
        """
        spec = self.kinds[kind]
        plan = self.plans[kind]
        shard_ids = plan.worker_shards(self.index)
        if tuple(seeds.shape) != (len(shard_ids), 2):
            raise ValueError(f"seeds must have shape [{len(shard_ids)}, 2]; got {tuple(seeds.shape)}")
        first = plan.worker_bounds(self.index)[0]
        bounds = plan.shard_bounds()
        parts = []
        for j, s in enumerate(shard_ids):
            a, b = bounds[s]
            env = self._env(kind, s, b - a)
            env.set_seed(int(seeds[j, 0]))
            rows = slice(a - first, b - first)
            obs_dtype = env.full_observation_spec["observation"].dtype
            if spec.family == "linear":
                policy = self._linear_policy(kind, env)
                policy.set_theta(inputs.get("theta")[rows].to(obs_dtype))
            else:
                # One "trial" per episode, with its trial's (M, σ): the noise of shard s is drawn
                # from its own generator, randn([E_s, 1, 1, k]) per step.
                policy = GaussianPolicy(
                    self._features[kind],
                    inputs.get("mu")[rows].to(obs_dtype),
                    inputs.get("sigma")[rows].to(obs_dtype),
                    generator=torch.Generator().manual_seed(int(seeds[j, 1])),
                )
            parts.append(rollout_fixed_horizon(env, policy, spec.horizon, engine=spec.engine))
        return parts[0] if len(parts) == 1 else torch.cat(parts, 0)


def _encode_error(err: BaseException) -> tuple[str, str]:
    """(traceback text, base64 pickle of the exception or "" if it does not round-trip)."""
    text = "".join(traceback.format_exception(err))
    try:
        blob = pickle.dumps(err)
        pickle.loads(blob)
        return text, base64.b64encode(blob).decode()
    except Exception:
        return text, ""


class ShardEnv(EnvBase):
    """A :class:`ShardWorker` behind TorchRL's ``EnvBase``, for :class:`~torchrl.envs.ParallelEnv`.

    Batch ``[]``; one ``step`` is one collection of the worker's shards. Input: ``"kind"``
    (index into the sorted kind names), ``"inputs"`` (``[E_w]``), ``"seeds"`` (``[S_w, 2]``);
    output: ``"rollout"`` (``[E_w, T]``), and ``"error"``/``"exception"`` (non-tensor strings,
    empty unless the worker raised: the exception is sent back instead of killing the process).
    The episode dimension varies between workers and kinds, so ``"rollout"`` is left out of the
    specs (ParallelEnv then exchanges whole TensorDicts through its pipes).
    """

    def __init__(self, worker: ShardWorker) -> None:
        super().__init__(device="cpu", batch_size=torch.Size([]))
        self.worker = worker
        self.kind_names = sorted(worker.kinds)
        self.observation_spec = Composite(error=NonTensor(shape=()), exception=NonTensor(shape=()))
        self.action_spec = Composite(kind=Unbounded(shape=(), dtype=torch.int64))
        self.reward_spec = Unbounded(shape=(1,))
        self.full_done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool),
        )

    def _flags(self) -> dict[str, torch.Tensor]:
        return {"done": torch.zeros(1, dtype=torch.bool), "terminated": torch.zeros(1, dtype=torch.bool)}

    def _set_seed(self, seed: int | None) -> None:
        """Seeds come with every call (one per shard); nothing to seed here."""

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        out = TensorDict(self._flags(), batch_size=[], device="cpu")
        out.set_non_tensor("error", "")
        out.set_non_tensor("exception", "")
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = TensorDict({"reward": torch.zeros(1), **self._flags()}, batch_size=[], device="cpu")
        try:
            kind = self.kind_names[int(tensordict.get("kind"))]
            out.set("rollout", self.worker.run(kind, tensordict.get("inputs"), tensordict.get("seeds")))
            error, exception = "", ""
        except Exception as err:  # sent back and raised in the master
            error, exception = _encode_error(err)
        out.set_non_tensor("error", error)
        out.set_non_tensor("exception", exception)
        return out


# ---------------------------------------------------------------------------- master side
class _WorkerLost(Exception):
    """A backend lost a worker (internal: the collector retries or raises WorkerDiedError)."""


def _exit_reason(code: int | None) -> str:
    if code is None:
        return "no exit code"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def _raise_from_worker(error: str, exception: str, where: str) -> None:
    if exception:
        err = pickle.loads(base64.b64decode(exception))
        err.add_note(f"raised in {where}; worker traceback:\n{error}")
        raise err
    raise RuntimeError(f"{where} raised:\n{error}")


class _Serial:
    """All shards in this process, one after another."""

    def __init__(self, workers: list[ShardWorker]) -> None:
        self.workers = workers

    def run(self, kind: str, inputs: list[TensorDict], seeds: list[torch.Tensor]) -> list[TensorDict]:
        return [w.run(kind, i, s) for w, i, s in zip(self.workers, inputs, seeds)]

    def close(self) -> None:
        self.workers = []


class _Processes:
    """TorchRL's ParallelEnv of :class:`ShardEnv`, one process per worker (spawned)."""

    def __init__(self, workers: list[ShardWorker]) -> None:
        from torchrl.envs import ParallelEnv

        self.workers = workers
        self.kind_names = sorted(workers[0].kinds)
        # A spawned child first sets the parent's *global* start method. Inside a joblib/loky
        # worker (hydra/launcher=joblib) that is "loky", unknown to a fresh interpreter, and the
        # children die before they start: spawn them with the global method set to "spawn".
        method = multiprocessing.get_start_method(allow_none=True)
        foreign = method not in (None, "spawn", "fork", "forkserver")
        if foreign:
            multiprocessing.set_start_method("spawn", force=True)
        try:
            self.env = ParallelEnv(
                len(workers),
                [functools.partial(ShardEnv, w) for w in workers],
                metadata_from_workers=True,  # the workers build their envs (started here, eagerly)
                use_buffers=False,  # whole TensorDicts through the pipes (module docstring)
                num_threads=torch.get_num_threads(),  # leave this process' threads as they are
                num_sub_threads=1,
                mp_start_method="spawn",
            )
        finally:
            if foreign:
                multiprocessing.set_start_method(method, force=True)
        self.env.reset()

    def _dead(self) -> list[str]:
        dead = []
        for i, proc in enumerate(getattr(self.env, "_workers", None) or []):  # ParallelEnv's processes
            try:
                if proc.is_alive():
                    continue
                code = proc.exitcode
            except ValueError:  # the process object was closed by ParallelEnv's shutdown
                code = None
            dead.append(f"worker {i} (pid {proc.pid}, {_exit_reason(code)})")
        return dead

    def run(self, kind: str, inputs: list[TensorDict], seeds: list[torch.Tensor]) -> list[TensorDict]:
        index = self.kind_names.index(kind)
        request = LazyStackedTensorDict.lazy_stack(
            [
                TensorDict({"kind": torch.tensor(index), "inputs": i, "seeds": s}, batch_size=[])
                for i, s in zip(inputs, seeds)
            ]
        )
        try:
            out = self.env.step(request)
        except Exception as err:
            # A killed worker's pipe reports EOF a moment before its exit can be collected (a
            # moment that grows with the machine's load; the wait ends as soon as it is seen).
            deadline = time.monotonic() + 30.0
            while not (dead := self._dead()) and time.monotonic() < deadline:
                time.sleep(0.05)
            if dead:
                raise _WorkerLost(f"{', '.join(dead)} died ({type(err).__name__}: {err})") from err
            raise
        results = []
        for worker, reply in zip(self.workers, out.get("next").unbind(0)):
            error = reply.get_non_tensor("error")
            if error:
                _raise_from_worker(error, reply.get_non_tensor("exception"), worker.describe(kind))
            results.append(reply.get("rollout"))
        return results

    def close(self) -> None:
        threads = torch.get_num_threads()
        procs = list(getattr(self.env, "_workers", None) or [])
        try:
            if not self.env.is_closed:
                self.env.close(raise_if_closed=False)
        except (RuntimeError, OSError, EOFError, ValueError) as err:
            # After a death: "At least one process failed", or a broken pipe to the dead worker,
            # which can stop ParallelEnv's shutdown before it reached the others; or, on a loaded
            # machine, torchrl's check for a faulty worker terminating the others and closing them
            # 0.1 s later, before they have exited ("Cannot close a process while it is still
            # running", a ValueError). The loop below finishes what it left.
            log.debug("closing the collection workers: %s", err)
        finally:
            torch.set_num_threads(threads)  # ParallelEnv.close() raises the thread count
            for proc in procs:  # whatever ParallelEnv's shutdown did not reach
                try:
                    if proc.is_alive():
                        proc.terminate()
                        proc.join(30.0)
                        if proc.is_alive():
                            proc.kill()
                            proc.join(30.0)
                except ValueError:  # closed by ParallelEnv: it was joined
                    pass


class _RayShard:
    """The body of a Ray actor: a :class:`ShardWorker`."""

    def __init__(self, worker: ShardWorker, threads: int) -> None:
        torch.set_num_threads(threads)  # the CPUs the actor reserved (1 by default, as a process worker)
        self.worker = worker

    def run(self, kind: str, inputs: TensorDict, seeds: torch.Tensor) -> TensorDict:
        return self.worker.run(kind, inputs, seeds)

    def pid(self) -> int:
        return os.getpid()


class _RayActors:
    """One Ray actor per worker, on the running Ray instance or one started here."""

    def __init__(self, workers: list[ShardWorker], *, address: str | None, cpus_per_worker: float) -> None:
        from pgpe_rl._optional import require

        ray = require("ray")

        self.workers = workers
        self.owns_ray = False
        if not ray.is_initialized():
            # a local instance without its dashboard; a cluster as it is configured
            extra = {"include_dashboard": False} if address is None else {}
            ray.init(address=address, logging_level=logging.WARNING, **extra)
            self.owns_ray = True
        actor = ray.remote(num_cpus=cpus_per_worker, max_restarts=0)(_RayShard)
        self.actors = [actor.remote(w, max(1, int(cpus_per_worker))) for w in workers]

    def run(self, kind: str, inputs: list[TensorDict], seeds: list[torch.Tensor]) -> list[TensorDict]:
        import ray
        from ray.exceptions import RayActorError, RayTaskError

        refs = [a.run.remote(kind, i, s) for a, i, s in zip(self.actors, inputs, seeds)]
        results = []
        for worker, ref in zip(self.workers, refs):
            try:
                results.append(ray.get(ref))
            except RayActorError as err:
                first = (str(err).strip().splitlines() or [""])[0]
                raise _WorkerLost(f"the Ray actor of worker {worker.index} died ({type(err).__name__}: {first})") from err
            except RayTaskError as err:
                cause = err.cause if isinstance(err.cause, BaseException) else err
                cause.add_note(f"raised in {worker.describe(kind)}, a Ray actor")
                raise cause from None
        return results

    def close(self) -> None:
        import ray

        if not ray.is_initialized():
            return
        for a in self.actors:
            ray.kill(a, no_restart=True)
        self.actors = []
        if self.owns_ray:
            ray.shutdown()


class ShardedCollector:
    """Collections of fixed-length episodes in S shards on K workers (the module docstring).

    Workers start on the first collection and are reused until :meth:`close` (also a context
    manager).

    Args:
        make_env: picklable ``num_envs -> EnvBase`` (batch ``[num_envs]``), built in the workers.
        make_features: picklable ``env -> φ``.
        kinds: the collections, by name (e.g. ``"train"``, ``"eval"``).
        shards: S ≥ 1, the units of randomness; every kind needs ≥ S episodes.
        workers: K ≤ S.
        backend: ``"serial"`` (needs K = 1), ``"local"`` or ``"ray"``.
        retries: how many times a collection is retried with fresh workers after a worker died.
        ray_address: ``ray.init(address=...)`` when Ray is not initialised yet (``None``: a local
            instance; ``"auto"``: the running cluster).
        ray_cpus_per_worker: CPUs a Ray actor reserves.
    """

    def __init__(
        self,
        make_env: Callable[[int], EnvBase],
        make_features: Callable[[EnvBase], nn.Module],
        kinds: dict[str, CollectionKind],
        *,
        shards: int,
        workers: int,
        backend: Backend = "local",
        retries: int = 1,
        ray_address: str | None = None,
        ray_cpus_per_worker: float = 1.0,
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
        if backend == "serial" and workers != 1:
            raise ValueError(f"backend='serial' runs one worker; got workers={workers}")
        if retries < 0:
            raise ValueError(f"retries must be ≥ 0; got {retries}")
        for name, kind in kinds.items():
            if kind.family not in ("linear", "gaussian"):
                raise ValueError(f"kind {name!r}: family must be 'linear' or 'gaussian'; got {kind.family!r}")
            ShardPlan(kind.episodes, shards, workers)  # raises on a bad split
        self.kinds = dict(kinds)
        self.shards, self.num_workers, self.backend = shards, workers, backend
        self.retries = retries
        self.ray_address, self.ray_cpus_per_worker = ray_address, ray_cpus_per_worker
        self.workers = [
            ShardWorker(make_env, make_features, kinds, shards=shards, workers=workers, index=w) for w in range(workers)
        ]
        self.restarts = 0  # workers replaced after a death, over the collector's life
        self._engine: _Serial | _Processes | _RayActors | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def _start(self):
        if self._engine is None:
            if self.backend == "serial":
                self._engine = _Serial(self.workers)
            elif self.backend == "local":
                self._engine = _Processes(self.workers)
            else:
                self._engine = _RayActors(self.workers, address=self.ray_address, cpus_per_worker=self.ray_cpus_per_worker)
        return self._engine

    def close(self) -> None:
        """Stop the workers (a later collection starts fresh ones)."""
        engine, self._engine = self._engine, None
        if engine is not None:
            engine.close()

    def __enter__(self) -> ShardedCollector:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def worker_pids(self) -> list[int]:
        """The worker processes' ids (starting the workers if needed); ``[]`` for ``"serial"``."""
        engine = self._start()
        if isinstance(engine, _Processes):
            return [p.pid for p in engine.env._workers]
        if isinstance(engine, _RayActors):
            import ray

            return ray.get([a.pid.remote() for a in engine.actors])
        return []

    # -- collections -------------------------------------------------------------------------
    def _seeds(self, kind: str, env_seeds: Sequence[int], action_seeds: Sequence[int] | None) -> list[torch.Tensor]:
        if len(env_seeds) != self.shards or (action_seeds is not None and len(action_seeds) != self.shards):
            raise ValueError(f"give one seed per shard ({self.shards})")
        actions = [0] * self.shards if action_seeds is None else list(action_seeds)
        table = torch.tensor([[int(e), int(a)] for e, a in zip(env_seeds, actions)], dtype=torch.int64)
        return [table[self.workers[0].plans[kind].worker_shards(w)] for w in range(self.num_workers)]

    def _gather(self, kind: str, flat: dict[str, torch.Tensor], seeds: list[torch.Tensor], iteration: int) -> TensorDict:
        plan = self.workers[0].plans[kind]
        inputs = []
        for w in range(self.num_workers):
            a, b = plan.worker_bounds(w)
            inputs.append(TensorDict({k: v[a:b].clone() for k, v in flat.items()}, batch_size=[b - a]))
        for attempt in range(self.retries + 1):
            try:
                parts = self._start().run(kind, inputs, seeds)
                break
            except _WorkerLost as lost:
                self.close()
                self.restarts += 1
                if attempt == self.retries:
                    raise WorkerDiedError(
                        f"{lost} while collecting {kind!r} of iteration {iteration}; gave up after "
                        f"{self.retries} retr{'y' if self.retries == 1 else 'ies'} with fresh workers "
                        "(collector.retries). Nothing of this iteration was returned, so nothing of "
                        "it entered the replay store; the last checkpoint resumes the run."
                    ) from lost.__cause__
                log.warning("%s while collecting %r of iteration %d; retrying with fresh workers (%d of %d)",
                            lost, kind, iteration, attempt + 1, self.retries)
        return parts[0] if len(parts) == 1 else torch.cat(parts, 0)

    def _check_kind(self, kind: str, family: str, episodes: int) -> None:
        if kind not in self.kinds:
            raise KeyError(f"unknown collection kind {kind!r}; have {sorted(self.kinds)}")
        spec = self.kinds[kind]
        if spec.family != family:
            raise ValueError(f"kind {kind!r} is a {spec.family!r} collection, not {family!r}")
        if episodes != spec.episodes:
            raise ValueError(f"kind {kind!r} collects {spec.episodes} episodes per call; got {episodes}")

    def linear(
        self,
        kind: str,
        theta: torch.Tensor,
        *,
        env_seeds: Sequence[int],
        gamma: float,
        iteration: int = 0,
        eta: torch.Tensor | None = None,
        tau: torch.Tensor | None = None,
    ) -> EpisodeBatch:
        """:func:`~pgpe_rl.collectors.collect_linear`, sharded: θ ``[*B, N, d]``, one env seed
        per shard; the same :class:`EpisodeBatch`."""
        if theta.ndim < 2:
            raise ValueError(f"theta must have shape [*B, N, d]; got {tuple(theta.shape)}")
        if not bool(torch.isfinite(theta).all()):
            raise ValueError("theta contains NaN or inf")
        d = theta.shape[-1]
        self._check_kind(kind, "linear", math.prod(theta.shape[:-1]))
        if (eta is None) != (tau is None):
            raise ValueError("give both eta and tau (the sampler ρ′), or neither")
        if eta is not None and (eta.shape != (*theta.shape[:-2], d) or tau.shape != eta.shape):
            raise ValueError(f"eta and tau must have shape [*B, d] = {[*theta.shape[:-2], d]}")
        flat = {"theta": theta.detach().reshape(-1, d)}
        data = self._gather(kind, flat, self._seeds(kind, env_seeds, None), iteration)
        return linear_batch(data, theta, gamma=gamma, iteration=iteration, eta=eta, tau=tau)

    def gaussian(
        self,
        kind: str,
        mu: torch.Tensor,
        sigma: torch.Tensor,
        *,
        env_seeds: Sequence[int],
        action_seeds: Sequence[int],
        gamma: float,
        iteration: int = 0,
    ) -> EpisodeBatch:
        """:func:`~pgpe_rl.collectors.collect_gaussian`, sharded: M ``[*B, ℓ, k]``, σ ``[*B, k]``,
        one env seed and one action-noise seed per shard."""
        if mu.ndim < 2 or sigma.shape != (*mu.shape[:-2], mu.shape[-1]):
            raise ValueError(f"need mu [*B, ℓ, k] and sigma [*B, k]; got {tuple(mu.shape)}, {tuple(sigma.shape)}")
        if kind not in self.kinds:
            raise KeyError(f"unknown collection kind {kind!r}; have {sorted(self.kinds)}")
        trials, episodes = math.prod(mu.shape[:-2]), self.kinds[kind].episodes
        if trials == 0 or episodes % trials:
            raise ValueError(f"kind {kind!r}: its {episodes} episodes cannot be split into {trials} trials")
        n = episodes // trials
        self._check_kind(kind, "gaussian", trials * n)
        ell, k = mu.shape[-2:]
        flat = {
            "mu": mu.detach().unsqueeze(-3).expand(*mu.shape[:-2], n, ell, k).reshape(-1, ell, k),
            "sigma": sigma.detach().unsqueeze(-2).expand(*sigma.shape[:-1], n, k).reshape(-1, k),
        }
        data = self._gather(kind, flat, self._seeds(kind, env_seeds, action_seeds), iteration)
        return gaussian_batch(data, mu, sigma, gamma=gamma, iteration=iteration)
