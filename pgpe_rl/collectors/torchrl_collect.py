"""One episode per θ, by TorchRL's collectors, for any env outside the thesis' fused tasks.

The thesis' tasks run in a fused tensor loop (:func:`pgpe_rl.collectors.collect_linear`), which
stays where it is measurably faster. Every other TorchRL ``EnvBase`` (a Gymnasium task through
:func:`pgpe_rl.envs.make_gym_env`, a DeepMind Control task, a user's env) is collected here by
TorchRL's own collectors:

* ``workers=1`` (the default, as ``collector.workers`` elsewhere in pgpe_rl):
  ``torchrl.collectors.Collector`` in this process (the env is vectorised in process: no
  process per episode);
* ``workers=K`` ≥ 2: ``torchrl.collectors.MultiSyncCollector``, K worker processes with E/K
  episodes each;
* ``backend="ray"``: ``torchrl.collectors.distributed.RayCollector``, K ≥ 1 Ray actors (on this
  machine or a cluster).

**One θ per episode, one episode per θ.** Episode e (flat index b·N + n of θ ``[*B, N, d]``) runs
in env slot e with θ[e] from its first step to its end: the policy (:class:`EpisodePolicy`) holds
θ for all E episodes and looks each row's up by ``"episode_index"``, which
:class:`EpisodeIndex` writes on every worker's env. θ changes only between collections (a weight
update, then a full reset), never inside one. An episode ends at its first ``done``
(``terminated`` or ``truncated``) or at the horizon T; what the collector records after that
(an auto-reset env's next episode, still under the same θ, or a retired
:class:`~pgpe_rl.envs.GymEpisodesEnv` slot) is masked out: the record keeps the first episode of
each slot only.

**Chunks.** The collector runs ``chunk`` steps per batch (``reset_at_each_iter=False``; a full
``collector.reset()`` starts every collection) and the collection stops after the batch in which
the last episode ended, or at T: a task whose episodes end early (InvertedPendulum, Hopper, a
MountainCarContinuous that reaches the goal) does not pay for T steps. Ray's collector has no
reset, so with Ray a batch is the whole horizon with ``reset_at_each_iter=True``.

**Records** (``docs/DESIGN.md``), ``[*B, N]``: ``theta``, ``return`` = Σ_{t<L} γ^t r_t over the
episode's L steps, ``length`` L (int64), ``iteration``, ``sampler_eta``/``sampler_tau`` and
``sample_log_prob`` = log p(θ|ρ′) (so log w = log p(θ|ρ) − log p(θ|ρ′) depends on θ only, not on
L), ``trajectory`` (``observation`` ``[T, o]``, ``action`` ``[T, k]``, ``reward`` ``[T]``, zero
after step L, and ``mask`` ``[T]`` bool, true for the L steps), and, with a normaliser,
``obs_loc``/``obs_scale`` ``[o]``: the feature map the episode ran under.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Transform

from pgpe_rl.collectors.episodes import EpisodeBatch, check_finite_rollout, discounted_return, pgpe_records
from pgpe_rl.estimators.reinforce import statistics_terms, trajectory_statistics
from pgpe_rl.policies.episode import EpisodePolicy

__all__ = [
    "Backend",
    "EnvFactory",
    "EpisodeCollector",
    "EpisodeIndex",
    "collect_episodes",
    "gaussian_episode_batch",
    "episode_batch",
    "episode_policy",
]

Backend = Literal["local", "ray"]
#: ``create_env(num_envs, first_index=i)``: an env of batch ``[num_envs]`` whose slot j runs
#: episode i + j (a Gymnasium factory seeds slot j with seed + i + j, so that K workers
#: reproduce one process' episodes): e.g. ``functools.partial(make_gym_env, "Hopper-v5", seed=0)``.
EnvFactory = Callable[..., EnvBase]


class EpisodeIndex(Transform):
    """Writes ``"episode_index"`` ``[E_w]`` = first_index + arange(E_w) at every reset and step,
    so a worker's policy knows which θ rows its slots run."""

    def __init__(self, first_index: int, num_envs: int, key: str = "episode_index") -> None:
        super().__init__(in_keys=[], out_keys=[key])
        self.key = key
        self.register_buffer("index", torch.arange(first_index, first_index + num_envs, dtype=torch.int64))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.key, self.index.clone())
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        tensordict_reset.set(self.key, self.index.clone())
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        observation_spec[self.key] = Unbounded(shape=self.index.shape, dtype=torch.int64, device=observation_spec.device)
        return observation_spec


def _step_counter() -> Transform:
    """TorchRL's ``StepCounter`` writing ``"episode_step"`` (t of each slot's episode, 0 at its
    reset), which the Gaussian :class:`EpisodePolicy` reads its noise table by; no time limit."""
    from torchrl.envs import StepCounter

    return StepCounter(step_count_key="episode_step", update_done=False)


def _batched_base(env: EnvBase):
    """The ``SerialEnv`` or ``ParallelEnv`` under ``env``'s transforms, or None."""
    from torchrl.envs import ParallelEnv, SerialEnv

    while isinstance(env, TransformedEnv):
        env = env.base_env
    return env if isinstance(env, (SerialEnv, ParallelEnv)) else None


def _set_slot_seeds(env, first_index: int, seed: int | None = None, static_seed: bool = False):
    """``set_seed`` of a ``SerialEnv``/``ParallelEnv`` of E one-episode envs whose slot j runs episode
    first_index + j: sub-env j gets seed + first_index + j, as a Gymnasium slot does
    (:func:`pgpe_rl.envs.make_gym_env`). TorchRL's own gives every sub-env the same seed under
    ``static_seed=True`` (what the collectors pass, so that each worker gets the collection's
    seed), and every episode of a collection then starts from the same state."""
    from torchrl._utils import seed_generator
    from torchrl.envs import SerialEnv

    if seed is None:
        return type(env).set_seed(env, seed, static_seed=static_seed)
    if env.is_closed:
        env.start()
    if isinstance(env, SerialEnv):
        for j, sub in enumerate(env._envs):
            sub.set_seed(seed + first_index + j, static_seed=True)
    else:  # ParallelEnv: each worker process seeds its env (TorchRL's "seed" message)
        for j, channel in enumerate(env.parent_channels):
            channel.send(("seed", (seed + first_index + j, True)))
            msg, _ = channel.recv()
            if msg != "seeded":
                raise RuntimeError(f"expected 'seeded' from the ParallelEnv's worker {j}; got {msg!r}")
    return seed if static_seed else seed_generator(seed)


def seed_slots_apart(env: EnvBase, first_index: int = 0) -> EnvBase:
    """Give a ``SerialEnv``/``ParallelEnv`` (under any transforms) the per-slot seeds of
    :func:`_set_slot_seeds`, in place; any other env is left as it is (its ``_set_seed`` sees
    the collection's seed and places its slots itself). Returns ``env``."""
    base = _batched_base(env)
    if base is not None:
        base.set_seed = functools.partial(_set_slot_seeds, base, first_index)
    return env


def _indexed_env(create_env: EnvFactory, num_envs: int, first_index: int, count_steps: bool = False) -> EnvBase:
    env = create_env(num_envs, first_index=first_index)
    if tuple(env.batch_size) != (num_envs,):
        raise ValueError(f"create_env({num_envs}, first_index={first_index}) built an env of batch {tuple(env.batch_size)}")
    seed_slots_apart(env, first_index)
    env = TransformedEnv(env, EpisodeIndex(first_index, num_envs))
    if count_steps:
        env.append_transform(_step_counter())
    return env


def _observation_dim(env: EnvBase) -> int:
    """o, the length of the flat ``"observation"`` each slot's policy reads; a clear error with the
    TorchRL transform that fixes it when the env has no such entry or a non-flat one."""
    spec = env.full_observation_spec
    names = [k if isinstance(k, str) else ".".join(k) for k in spec.keys(True, True)]
    if "observation" not in spec.keys(True, True):
        keys = [k for k in spec.keys(True, True)]
        raise ValueError(
            f"the env's observation spec has no 'observation' entry (it has {names}); pgpe_rl's policies "
            "read one flat vector 'observation' per slot: concatenate yours into it, e.g. "
            f"TransformedEnv(env, CatTensors(in_keys={keys!r}, out_key='observation'))"
        )
    shape = tuple(spec["observation"].shape[len(env.batch_size):])
    if len(shape) != 1:
        raise ValueError(
            f"the env's 'observation' has shape {shape} per slot; pgpe_rl's policies read a flat vector: "
            f"flatten it, e.g. TransformedEnv(env, FlattenObservation({-len(shape)}, -1, in_keys=['observation']))"
            if shape else
            "the env's 'observation' is a scalar per slot; pgpe_rl's policies read a vector: "
            "e.g. TransformedEnv(env, UnsqueezeTransform(-1, in_keys=['observation']))"
        )
    return int(shape[0])


def _action_dim(env: EnvBase) -> int:
    """k, the length of the flat ``"action"`` of each slot; a clear error with the TorchRL
    transform that fixes it for a scalar action per slot (before session 41 its spec ``[E]`` was
    read as k = E: one slot's check passed, and E slots trained a policy of E actions)."""
    shape = tuple(env.full_action_spec["action"].shape[len(env.batch_size):])
    if len(shape) != 1:
        raise ValueError(
            f"the env's 'action' is a scalar per slot (spec shape {tuple(env.full_action_spec['action'].shape)} for "
            f"batch {tuple(env.batch_size)}); pgpe_rl's policies write a vector [k] per slot: e.g. "
            "TransformedEnv(env, UnsqueezeTransform(-1, in_keys=[], in_keys_inv=['action']))"
            if not shape else
            f"the env's 'action' has shape {shape} per slot; pgpe_rl's policies write a flat vector [k] per slot"
        )
    return int(shape[0])


def action_bounds(env: EnvBase) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """(low, high) ``[k]`` float64 of one slot's action, from the env's action spec; (None, None)
    where the spec has no bounds or none of them is finite (an unbounded Box). A bound at the
    largest finite value of the spec's dtype is no bound: TorchRL's ``Unbounded`` spec reports
    its space as ±finfo.max, and ``Box(-finfo.max, finfo.max)`` is Gymnasium's idiom for an
    unbounded action; taken as bounds they gave a start τ₀ of 10³⁸ (0.5·h/√ℓ)."""
    action_spec = env.full_action_spec["action"]
    k = _action_dim(env)
    space = getattr(action_spec, "space", None)
    if not hasattr(space, "low"):
        return None, None
    low = space.low.reshape(-1, k)[0]
    high = space.high.reshape(-1, k)[0]
    if low.is_floating_point():
        big = torch.finfo(low.dtype).max
        low, high = low.masked_fill(low <= -big, -math.inf), high.masked_fill(high >= big, math.inf)
    low, high = low.to(torch.float64), high.to(torch.float64)
    if not bool(torch.isfinite(low).any() | torch.isfinite(high).any()):
        return None, None
    return low, high


def episode_policy(
    env: EnvBase,
    feature_map: nn.Module,
    num_episodes: int,
    *,
    dtype: torch.dtype = torch.float64,
    normalize_obs: bool = False,
    trials: int = 1,
    normalizer: nn.Module | None = None,
    clip_actions: bool = True,
    policy: nn.Module | None = None,
    gaussian: bool = False,
) -> EpisodePolicy:
    """The :class:`EpisodePolicy` for ``env``'s specs: observation dimension, action dimension,
    bounds (clipped to if ``clip_actions`` and the action spec is bounded) and dtype.

    Args:
        env: any env of the task (its specs are read, it is not stepped).
        feature_map: φ (``out_features`` = ℓ); θ has d = ℓ·k (or ``policy.param_dim``).
        num_episodes: E.
        dtype: the policy's dtype (observations are cast to it).
        normalize_obs: put a new :class:`~pgpe_rl.envs.ObservationNormalizer` before φ, with
            statistics per trial (``trials`` B: episode b·N + n is trial b's).
        normalizer: put this one there instead (e.g. the training policy's, in the evaluation
            policy: the same module, so the same map).
        clip_actions: clip a to the action spec's bounds.
        policy: a θ-policy other than ``LinearPolicy(feature_map)`` (e.g. an ``MLPPolicy``).
        gaussian: REINFORCE's Gaussian policy around a = Θᵀφ(s) (:class:`EpisodePolicy`; the
            default θ-policy then writes φ).
    """
    from pgpe_rl.envs.normalizer import ObservationNormalizer
    from pgpe_rl.policies.linear import LinearPolicy

    action_spec = env.full_action_spec["action"]
    if action_spec.dtype is None or not action_spec.dtype.is_floating_point:
        raise ValueError(f"the env's action spec must be continuous (a floating Box); got {action_spec}")
    k = _action_dim(env)
    obs_dim = _observation_dim(env)
    low, high = action_bounds(env) if clip_actions else (None, None)
    inner = LinearPolicy(feature_map, action_dim=k, features_key="features" if gaussian else None) if policy is None else policy
    return EpisodePolicy(
        inner,
        num_episodes,
        dtype=dtype,
        normalizer=normalizer if normalizer is not None else ObservationNormalizer(obs_dim, trials=trials) if normalize_obs else None,
        action_low=low,
        action_high=high,
        action_dtype=action_spec.dtype,
        gaussian=gaussian,
    )


class EpisodeCollector:
    """E episodes per collection, one θ each, through TorchRL's collectors (module docstring).

    Args:
        create_env: an :data:`EnvFactory` (``create_env(num_envs, first_index=i)``), or, in
            process only (``workers=1``, ``backend="local"``), an env of batch ``[E]`` itself.
        policy: the :class:`EpisodePolicy` of E episodes (:func:`episode_policy`).
        horizon: T, the longest episode.
        workers: K. 1 (local): one ``Collector`` in this process; K ≥ 2: K processes
            (``MultiSyncCollector``); with ``backend="ray"``, K Ray actors; E/K episodes each.
        backend: ``"local"`` (this machine) or ``"ray"``.
        chunk: steps per collector batch (``None``: min(T, 50)); collection stops after the
            batch in which every episode has ended. Ray always takes the whole horizon.
        ray_options: keyword arguments of ``RayCollector`` (e.g. ``ray_init_config``,
            ``remote_configs``).
    """

    def __init__(
        self,
        create_env: EnvFactory | EnvBase,
        policy: EpisodePolicy,
        *,
        horizon: int,
        workers: int = 1,
        backend: Backend = "local",
        chunk: int | None = None,
        ray_options: dict[str, Any] | None = None,
    ) -> None:
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive int; got {horizon!r}")
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"collector.workers must be an int >= 1; got {workers!r}")
        if backend not in ("local", "ray"):
            raise ValueError(f"collector.backend must be 'local' or 'ray'; got {backend!r}")
        if not isinstance(policy, EpisodePolicy):
            raise TypeError(f"policy must be an EpisodePolicy; got {type(policy).__name__}")
        if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
            raise ValueError(f"chunk must be a positive int or None; got {chunk!r}")
        num = policy.num_episodes
        remote = 0 if (workers == 1 and backend == "local") else workers  # 0: in this process
        if remote and num % workers:
            raise ValueError(
                f"collector.workers={workers} must divide the {num} parallel episodes "
                "(trials·episodes): each worker runs an equal share"
            )
        if isinstance(create_env, EnvBase) and remote:
            raise ValueError("worker processes or Ray actors need an env factory (each builds its own env), not an env")
        if policy.gaussian:  # before any worker gets the policy: the shipped buffers keep their shape
            policy.allocate_noise(horizon)
        self.policy, self.horizon, self.workers, self.backend = policy, horizon, workers, backend
        self._remote = remote
        self.num_episodes = num
        self.chunk = horizon if backend == "ray" else min(horizon, chunk or 50)
        self.env: EnvBase | None = None
        self._owns_env = False
        self._iterator = None
        common = dict(
            frames_per_batch=num * self.chunk,
            total_frames=-1,
            # Ray's collector cannot be reset: each batch is a whole collection, started fresh.
            reset_at_each_iter=backend == "ray",
            split_trajs=False,
        )
        if remote == 0:
            from torchrl.collectors import Collector

            if isinstance(create_env, EnvBase):
                env = create_env
            else:
                env, self._owns_env = create_env(num, first_index=0), True
            seed_slots_apart(env)  # a SerialEnv's slots get seeds of their own (_set_slot_seeds)
            # an env passed in gets its own set_seed back at shutdown
            self._lent_base = None if self._owns_env else _batched_base(env)
            if tuple(env.batch_size) != (num,):
                raise ValueError(
                    f"the env must have batch [E] = [{num}] (one slot per episode); got {tuple(env.batch_size)}"
                    + (
                        ": an env of one episode at a time can be batched, e.g. "
                        f"torchrl.envs.SerialEnv({num}, make_env), or for a Gymnasium id "
                        f"pgpe_rl.envs.make_gym_env(id, {num})"
                        if not tuple(env.batch_size) else ""
                    )
                )
            if policy.gaussian:
                env = TransformedEnv(env, _step_counter())  # a wrapper: the env given is not changed
            self.env = env
            self._collector = Collector(
                env,
                policy,
                **common,
                auto_register_policy_transforms=False,
                trust_policy=True,
            )
        elif backend == "local":
            from torchrl.collectors import MultiSyncCollector
            from torchrl.weight_update import SharedMemWeightSyncScheme

            share = num // workers
            self._collector = MultiSyncCollector(
                [functools.partial(_indexed_env, create_env, share, w * share, policy.gaussian) for w in range(workers)],
                policy,
                **common,
                cat_results="stack",
                auto_register_policy_transforms=False,
                trust_policy=True,
                # Workers see new θ only at update_policy_weights_(), between collections.
                weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            )
        else:
            from pgpe_rl._optional import require

            require("ray")
            from torchrl.collectors.distributed import RayCollector

            share = num // workers
            options = dict(ray_options or {})
            options.setdefault("remote_configs", {"num_cpus": 1, "num_gpus": 0})
            collector_kwargs = options.pop("collector_kwargs", {})
            collector_kwargs.setdefault("auto_register_policy_transforms", False)
            collector_kwargs.setdefault("trust_policy", True)
            # RayCollector stops at once with total_frames=-1 (it compares collected < total).
            common["total_frames"] = 2**62
            self._collector = RayCollector(
                [functools.partial(_indexed_env, create_env, share, w * share, policy.gaussian) for w in range(workers)],
                policy,
                **common,
                sync=True,
                collector_kwargs=collector_kwargs,
                **options,
            )

    # ------------------------------------------------------------------ collection
    def _batches(self):
        if self._iterator is None:
            self._iterator = iter(self._collector)
        return self._iterator

    def _flat(self, data: TensorDictBase) -> TensorDictBase:
        """A collector batch as ``[E, chunk]``, episodes in index order (a copy)."""
        keys = ["observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done")]
        if self.policy.gaussian:
            keys += ["action_sample", "features"]
        if self._remote:
            keys.append("episode_index")
        data = data.select(*keys)
        if data.batch_dims == 3:  # MultiSync's stack / Ray's: [K, E/K, chunk]
            data = data.reshape(-1, data.shape[-1])
        if self._remote:
            order = data.get("episode_index")[:, 0].argsort()
            data = data[order].exclude("episode_index")
        return data.clone()

    def rollout(self, theta: torch.Tensor) -> TensorDictBase:
        """Run one episode per row of θ ``[E, d]``; the collected frames ``[E, t]`` (t ≤ T)."""
        self.policy.set_theta(theta)
        if self._remote:
            self._collector.update_policy_weights_()
        if self.backend != "ray":
            self._collector.reset()  # a fresh episode in every slot, under the new θ
        batches, steps = [], 0
        ended = torch.zeros(self.num_episodes, dtype=torch.bool)
        iterator = self._batches()
        while steps < self.horizon:
            data = self._flat(next(iterator))
            batches.append(data)
            steps += data.shape[-1]
            ended |= data.get(("next", "done")).reshape(self.num_episodes, -1).any(-1)
            if bool(ended.all()):
                break
        data = batches[0] if len(batches) == 1 else torch.cat(batches, dim=1)
        return data[:, : self.horizon]

    def collect(
        self,
        theta: torch.Tensor,
        *,
        gamma: float,
        iteration: int = 0,
        eta: torch.Tensor | None = None,
        tau: torch.Tensor | None = None,
        update_normalizer: bool = True,
        gaussian: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> EpisodeBatch:
        """One episode per θ ``[*B, N, d]`` (prod(B)·N = E): :func:`episode_batch` of the frames.

        ``gaussian`` = (M ``[*B, ℓ, k]``, σ ``[*B, k]``): the episodes ran REINFORCE's Gaussian
        policy (θ = M row-major, the noise set on the policy by the caller): the records are
        those of the REINFORCE family (:func:`gaussian_episode_batch`).

        ``update_normalizer``: add the collected states to the policy's normaliser's running
        statistics (its applied ``loc``/``scale`` change only at its ``refresh()``); pass
        ``False`` for an evaluation.
        """
        if theta.ndim < 2 or math.prod(theta.shape[:-1]) != self.num_episodes:
            raise ValueError(
                f"theta must have shape [*B, N, d] with prod(B)·N = {self.num_episodes} episodes; got "
                f"{tuple(theta.shape)}"
            )
        if theta.shape[-1] != self.policy.param_dim:
            raise ValueError(f"theta's last dimension must be d = {self.policy.param_dim}; got {tuple(theta.shape)}")
        if not bool(torch.isfinite(theta).all()):
            raise ValueError("theta contains NaN or inf")
        _check_sampler(theta, eta, tau)
        normalizer = self.policy.normalizer
        stats = None
        if normalizer is not None:
            trials = math.prod(theta.shape[:-2])
            if normalizer.trials not in (1, trials):
                raise ValueError(
                    f"the normaliser has statistics for {normalizer.trials} trials; theta "
                    f"{tuple(theta.shape)} has {trials}"
                )
            stats = (normalizer.loc.clone(), normalizer.scale.clone())
        data = self.rollout(theta.detach().reshape(self.num_episodes, -1).to(self.policy.dtype))
        batch = episode_batch(
            data, theta, horizon=self.horizon, gamma=gamma, iteration=iteration, eta=eta, tau=tau, obs_stats=stats
        )
        if normalizer is not None and update_normalizer:
            traj = batch.records.get("trajectory")
            obs, mask = traj.get("observation"), traj.get("mask")
            if normalizer.trials > 1:  # [*B, N, T, o] → [B, N·T, o]
                obs, mask = obs.reshape(normalizer.trials, -1, obs.shape[-1]), mask.reshape(normalizer.trials, -1)
            normalizer.update(obs, mask)
        if gaussian is not None:
            return gaussian_episode_batch(data, batch, *gaussian, iteration=iteration)
        return batch

    def set_seed(self, seed: int) -> None:
        """Seed the next collection: every slot's env, in this process or on every worker, gets
        the same ``seed`` (``static_seed=True``), so that slot j of a worker whose first episode
        index is i draws what slot i + j of one env of E slots draws (a Gymnasium env seeds its
        slot with seed + i + j; a ``SerialEnv``/``ParallelEnv`` is given that rule by
        :func:`seed_slots_apart`). Through the collector's own ``set_seed`` (TorchRL's
        ``Collector``, ``MultiSyncCollector`` or ``RayCollector``); in this process followed by a
        full reset, as ``MultiSyncCollector.set_seed`` resets its workers' envs."""
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise TypeError(f"seed must be an int; got {seed!r}")
        if not 0 <= seed < 2**32:
            # a worker process also seeds numpy's global generator with it (np.random.seed)
            raise ValueError(f"seed must be in [0, 2**32); got {seed}")
        self._collector.set_seed(seed, static_seed=True)
        if self._remote == 0:
            # TorchRL's multi-process collector resets its workers' envs after seeding them; so
            # does this one, so that an env whose resets draw from its seed (a SerialEnv of
            # Gymnasium envs) runs the same episodes on K workers as here
            self._collector.reset()

    # ------------------------------------------------------------------ lifetime
    def shutdown(self) -> None:
        """Stop the collector (its workers, if any) and close an env built here; a ``SerialEnv``/
        ``ParallelEnv`` passed in gets TorchRL's ``set_seed`` back (:func:`seed_slots_apart`)."""
        lent, self._lent_base = getattr(self, "_lent_base", None), None
        if lent is not None:
            lent.__dict__.pop("set_seed", None)
        collector, self._collector = getattr(self, "_collector", None), None
        if collector is not None:
            if self.backend == "ray":
                collector.shutdown(shutdown_ray=False)
            elif self._remote:
                collector.shutdown()
            else:
                collector.shutdown(close_env=self._owns_env)
        if self._owns_env and self.env is not None and not self.env.is_closed:
            self.env.close()

    def __enter__(self) -> EpisodeCollector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


def _check_sampler(theta: torch.Tensor, eta: torch.Tensor | None, tau: torch.Tensor | None) -> None:
    if (eta is None) != (tau is None):
        raise ValueError("give both eta and tau (the sampler ρ′), or neither")
    want = (*theta.shape[:-2], theta.shape[-1])
    if eta is not None and (tuple(eta.shape) != want or tuple(tau.shape) != want):
        raise ValueError(f"eta and tau must have shape [*B, d] = {list(want)}; got {tuple(eta.shape)} and {tuple(tau.shape)}")


def _padded(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Frames ``x`` ``[E, t, ...]`` (t ≤ T) as ``[E, T, ...]``: zero after each episode's end
    (``mask`` ``[E, T]``, the steps taken), whatever the env wrote there."""
    num, horizon = mask.shape
    if x.shape[1] < horizon:
        x = torch.cat([x, x.new_zeros((num, horizon - x.shape[1], *x.shape[2:]))], dim=1)
    m = mask.reshape(num, horizon, *([1] * (x.ndim - 2)))
    return torch.where(m, x, torch.zeros((), dtype=x.dtype))


def episode_batch(
    data: TensorDictBase,
    theta: torch.Tensor,
    *,
    horizon: int,
    gamma: float,
    iteration: int = 0,
    eta: torch.Tensor | None = None,
    tau: torch.Tensor | None = None,
    obs_stats: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> EpisodeBatch:
    """Records of frames ``data`` ``[E, t]`` (t ≤ T; slot e ran θ[e] of θ ``[*B, N, d]``).

    Episode e is the frames up to and including its first ``("next", "done")`` (or all T): its
    length L, its mask, its return Σ_{t<L} γ^t r_t (the zero-padded rewards through
    :func:`~pgpe_rl.collectors.discounted_return`). Frames after the end, whatever the env wrote
    there, are zeroed before the non-finite check, so only the episode itself is checked.
    ``obs_stats``: the normaliser's (loc, scale) ``[B', o]`` (B' = 1 or prod(B)) the episodes ran
    under, recorded as ``obs_loc``/``obs_scale``.

    ``trajectories`` of the returned batch: ``observation``, ``action``, ``("next", "reward")``
    and ``mask``, ``[*B, N, T]`` (not TorchRL's full rollout layout).
    """
    _check_sampler(theta, eta, tau)
    batch_shape, n, d = tuple(theta.shape[:-2]), theta.shape[-2], theta.shape[-1]
    num, steps = data.shape
    if num != math.prod(batch_shape) * n:
        raise ValueError(f"data has {num} episodes; theta {tuple(theta.shape)} has {math.prod(batch_shape) * n}")
    if steps > horizon:
        raise ValueError(f"data has {steps} steps, more than the horizon {horizon}")
    done = data.get(("next", "done")).reshape(num, steps)
    ended = done.any(-1)
    if steps < horizon and not bool(ended.all()):
        raise ValueError(f"data stops at step {steps} < T = {horizon} while an episode is still running")
    # argmax of a bool row: its first True (torch returns the first maximal index)
    last = torch.where(ended, done.to(torch.uint8).argmax(-1), torch.full_like(ended, steps - 1, dtype=torch.int64))
    length = last + 1
    mask = torch.arange(horizon).expand(num, horizon) < length.unsqueeze(-1)
    obs = _padded(data.get("observation"), mask)
    action = _padded(data.get("action"), mask)
    reward = _padded(data.get(("next", "reward")).reshape(num, steps), mask)
    clean = TensorDict(
        {
            "observation": obs,
            "action": action,
            "next": {"observation": _padded(data.get(("next", "observation")), mask), "reward": reward.unsqueeze(-1)},
        },
        batch_size=(num, horizon),
    )
    check_finite_rollout(clean, iteration=iteration, batch_shape=batch_shape)

    full = (*batch_shape, n)
    reward_b = reward.reshape(*full, horizon)
    returns = discounted_return(reward_b.to(theta.dtype), gamma)
    trajectory = TensorDict(
        {
            "observation": obs.reshape(*full, horizon, -1),
            "action": action.reshape(*full, horizon, -1),
            "reward": reward_b,
            "mask": mask.reshape(*full, horizon),
        },
        batch_size=(*full, horizon),
    )
    records = pgpe_records(theta, returns, trajectory, iteration=iteration, eta=eta, tau=tau)
    records.set("length", length.reshape(full))
    if obs_stats is not None:  # [B', o] with B' = 1 or prod(B): each record's trial's
        for key, stat in zip(("obs_loc", "obs_scale"), obs_stats):
            o = stat.shape[-1]
            shape = (*([1] * len(batch_shape)), 1, o) if stat.shape[0] == 1 else (*batch_shape, 1, o)
            records.set(key, stat.to(theta.dtype).reshape(shape).expand(*full, o))
    trajectories = TensorDict(
        {"observation": trajectory.get("observation"), "action": trajectory.get("action"),
         "next": {"reward": reward_b.unsqueeze(-1)}, "mask": trajectory.get("mask")},
        batch_size=(*full, horizon),
    )
    return EpisodeBatch(trajectories=trajectories, returns=returns, records=records)


def gaussian_episode_batch(
    data: TensorDictBase, batch: EpisodeBatch, mu: torch.Tensor, sigma: torch.Tensor, *, iteration: int = 0
) -> EpisodeBatch:
    """The REINFORCE family's records of episodes that may end early: ``data`` ``[E, t]`` from an
    :class:`EpisodePolicy` with ``gaussian=True`` under (M ``[*B, ℓ, k]``, σ ``[*B, k]``), and
    ``batch`` its :func:`episode_batch` (the returns, lengths and mask).

    φ(s̃ₜ) and the sampled, unclipped aₜ (the action the likelihood is of; the env applied its
    clip), zero after the episode's end, go to the batch's ``trajectories`` (``features`` ``[T, ℓ]``,
    ``action_sample`` ``[T, k]``). Each record holds their statistics (:func:`~pgpe_rl.estimators.
    reinforce.trajectory_statistics`, float64: the sums over the steps taken) instead of the T
    steps (at T = 1000 the steps of a record are ~120 KB, its statistics ~1.5 KB: the reuse window
    of IW-REINFORCE-OB keeps every iteration); its ``length`` Lₙ; ``sample_log_prob``
    Σ_{t<Lₙ} log π(aₜ|sₜ; M, σ), from the statistics as the loss forms it (so the log-weight of a
    record at the (M, σ) that drew it is 0 exactly); ``return``, ``sampler_mu``, ``sampler_sigma``,
    ``iteration`` and the normaliser's ``obs_loc``/``obs_scale`` as the PGPE records hold them."""
    records = batch.records
    full = tuple(records.batch_size)
    mask = records.get(("trajectory", "mask"))  # [*B, N, T]
    flat_mask = mask.reshape(-1, mask.shape[-1])
    features, action = (_padded(data.get(key).to(mu.dtype), flat_mask).reshape(*mask.shape, -1)
                        for key in ("features", "action_sample"))
    stats = trajectory_statistics(action.to(torch.float64), features.to(torch.float64))
    length = records.get("length")
    log_q = statistics_terms(stats, length, mu.detach().to(torch.float64), sigma.detach().to(torch.float64)).log_prob
    k = int(mu.shape[-1])
    out = TensorDict(
        {
            "features_gram": stats.gram,
            "features_action": stats.features_action,
            "action_sq": stats.action_sq,
            "length": length,
            "return": records.get("return"),
            "sample_log_prob": log_q.to(mu.dtype),
            "sampler_mu": mu.detach().clone().unsqueeze(-3).expand(*full, *mu.shape[-2:]),
            "sampler_sigma": sigma.detach().clone().unsqueeze(-2).expand(*full, k),
            "iteration": torch.full(full, iteration, dtype=torch.int64),
        },
        batch_size=full,
    )
    for key in ("obs_loc", "obs_scale"):
        if key in records.keys():
            out.set(key, records.get(key))
    trajectories = batch.trajectories.clone(False)
    trajectories.set("features", features)
    trajectories.set("action_sample", action)
    return EpisodeBatch(trajectories=trajectories, returns=batch.returns, records=out)


def collect_episodes(
    env: EnvBase,
    feature_map: nn.Module,
    theta: torch.Tensor,
    *,
    horizon: int,
    gamma: float,
    iteration: int = 0,
    eta: torch.Tensor | None = None,
    tau: torch.Tensor | None = None,
    clip_actions: bool = True,
    dtype: torch.dtype | None = None,
) -> EpisodeBatch:
    """One collection with a fresh single-process collector (a convenience; a training loop keeps
    one :class:`EpisodeCollector`). ``env`` has batch ``[prod(B)·N]``; ``dtype``: θ's by default."""
    num = math.prod(theta.shape[:-1])
    policy = episode_policy(env, feature_map, num, dtype=dtype or theta.dtype, clip_actions=clip_actions)
    with EpisodeCollector(env, policy, horizon=horizon) as collector:
        return collector.collect(theta, gamma=gamma, iteration=iteration, eta=eta, tau=tau)
