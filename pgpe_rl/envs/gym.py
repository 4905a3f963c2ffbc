"""Any Gymnasium task as a batched TorchRL ``EnvBase`` of one-episode slots, in this process.

:func:`make_gym_env` builds :class:`GymEpisodesEnv`: ``num_envs`` instances of
``gymnasium.make(id)`` stepped in a Python loop in the calling process (like Gymnasium's
``SyncVectorEnv``; no worker process, so 100 parallel episodes cost one process' memory rather
than 100 torch-importing ones: torchrl's ``GymEnv(id, num_envs=n)`` builds an ``AsyncVectorEnv``,
one process per sub-env). What it adds to a plain vector env, and why:

* **dtype.** Observations and rewards are cast to ``dtype`` (the policy's; Gymnasium's MuJoCo
  tasks observe in float64 and act in float32). The action spec keeps the action space's dtype
  and bounds (a ``Bounded`` spec): pgpe_rl's policies compute in their own dtype, clip to the
  bounds and cast to the spec's dtype (:class:`pgpe_rl.policies.EpisodePolicy`), so the env
  receives, and charges its cost on, the action that was applied.
* **One episode per slot and reset.** PGPE runs one episode per θ. A slot whose episode ended
  (``terminated`` or ``truncated``, e.g. Gymnasium's ``TimeLimit``) and that is then reset by a
  *partial* reset (a ``"_reset"`` mask: what TorchRL's ``Collector`` does to done sub-envs) is
  **retired** instead: it is not reset and no longer stepped (its reward is 0, its observation
  frozen, never ``done`` again), so no second episode runs under the same θ and no physics is
  spent on frames the collector discards. A full reset (no ``"_reset"`` entry, or an all-true one
  when every slot is retired) starts a fresh episode in every slot.
* **Lazy full resets.** A full reset of slots that have not stepped since their last full reset
  returns the same observations (TorchRL's collectors reset once when they are built and again at
  each ``reset_at_each_iter`` batch): so slot i's k-th episode is the k-th reset of its Gymnasium
  env, ``reset(seed=seed + i)`` for the first, whatever the collector did before.
* **Clear errors** naming the field (``env.id`` by default) for an unknown id, a discrete or any
  non-``Box`` action space, a non-floating ``Box``.

Observation spaces other than a 1-D ``Box`` (a ``Dict``, an image ``Box``) are flattened with
Gymnasium's ``FlattenObservation``. The env writes ``"observation"``, ``"reward"``, ``"done"``,
``"terminated"`` and ``"truncated"``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from pgpe_rl._optional import require

__all__ = ["GymEpisodesEnv", "GymSpaceError", "make_gym_env", "check_gym_id", "is_mujoco_task"]


class GymSpaceError(ValueError):
    """A Gymnasium task pgpe_rl cannot drive (unknown id, discrete or non-Box action space)."""


def _describe(space: Any) -> str:
    """The space as Gymnasium prints it (``Discrete(4)``, ``Box(-1.0, 1.0, (3,), float32)``: the type is
    in it already); its type's name first only where its repr leaves it out."""
    text = str(space)
    name = type(space).__name__
    return text if text.startswith(name) else f"{name} {text}"


def _check_action_space(space: Any, field: str, env_id: str) -> None:
    spaces = require("gymnasium").spaces
    where = f"{field}={env_id!r}"
    if isinstance(space, (spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)):
        raise GymSpaceError(
            f"{where} has a discrete action space ({_describe(space)}); pgpe_rl's policies are "
            "continuous (a = Θᵀφ(s)) and need a Box action space"
        )
    if not isinstance(space, spaces.Box):
        raise GymSpaceError(
            f"{where} has a {type(space).__name__} action space ({space}), not a Box; pgpe_rl's "
            "policies need one continuous Box action space"
        )
    if not np.issubdtype(space.dtype, np.floating):
        raise GymSpaceError(
            f"{where} has an integer Box action space ({_describe(space)}, dtype {space.dtype}); "
            "pgpe_rl's policies need a floating Box"
        )
    if len(space.shape) != 1:
        raise GymSpaceError(
            f"{where} has an action Box of shape {space.shape}; pgpe_rl's policies need a 1-D "
            "action vector [k]"
        )


def is_mujoco_task(env_id: str) -> bool:
    """Whether Gymnasium's registry has ``env_id`` as one of its MuJoCo tasks (its entry point);
    False for an id it does not know yet (a ``module:`` id whose module is not imported)."""
    gym = require("gymnasium")
    try:
        return "mujoco" in str(gym.spec(env_id).entry_point)
    except Exception:  # NameNotFound and the like, or the import of a 'module:' id's module
        return False


def _make_one(env_id: str, field: str, make_kwargs: Mapping[str, Any]) -> Any:
    gym = require("gymnasium")
    module_name, sep, _ = env_id.partition(":") if isinstance(env_id, str) else ("", "", "")
    if sep:  # 'module:Name-v0': Gymnasium imports the module, whose import registers the id
        from pgpe_rl.envs.factory import import_module_here

        try:
            import_module_here(module_name)  # also from the current directory
        except ModuleNotFoundError as err:
            raise GymSpaceError(
                f"{field}={env_id!r}: cannot import module {module_name!r} ({err}); a 'module:Name-v0' id "
                "imports the module that registers Name-v0 (installed, or in the current directory: the "
                f"one pgpe-train or pgpe-eval is started from; here {os.getcwd()!r})"
            ) from err
    try:
        env = gym.make(env_id, **make_kwargs)
    except (gym.error.DependencyNotInstalled, ImportError) as err:
        import importlib.util

        hint = ("; Gymnasium's MuJoCo tasks need pip install -c constraints.txt 'gymnasium[mujoco]'"
                if is_mujoco_task(env_id) and importlib.util.find_spec("mujoco") is None else "")  # not for Hopper-v2's mujoco-py
        raise ModuleNotFoundError(f"{field}={env_id!r} needs a package that is not installed ({err}){hint}") from err
    except gym.error.Error as err:  # NameNotFound, VersionNotFound, NamespaceNotFound, ...
        raise GymSpaceError(f"{field}={env_id!r} is not a Gymnasium id this install knows: {err}") from err
    _check_action_space(env.action_space, field, env_id)
    obs = env.observation_space
    if not (isinstance(obs, gym.spaces.Box) and len(obs.shape) == 1):
        try:
            env = gym.wrappers.FlattenObservation(env)
        except Exception as err:  # a space Gymnasium cannot flatten (Sequence, Graph, ...)
            env.close()
            raise GymSpaceError(
                f"{field}={env_id!r} has an observation space ({_describe(obs)}) that Gymnasium "
                f"cannot flatten into a vector: {err}"
            ) from err
    return env


def check_gym_id(env_id: str, *, field: str = "env.id", **make_kwargs: Any) -> None:
    """Raise :class:`GymSpaceError` (naming ``field``) unless ``env_id`` builds a task with one
    floating 1-D ``Box`` action space; for a config check before anything else is built."""
    _make_one(env_id, field, make_kwargs).close()


class GymEpisodesEnv(EnvBase):
    """``num_envs`` Gymnasium envs of one id, one episode per slot and reset (module docstring).

    Args:
        env_id: a Gymnasium id (``"Hopper-v5"``).
        num_envs: E, the batch ``[E]``.
        dtype: floating dtype of ``"observation"`` and ``"reward"``.
        seed: slot i's Gymnasium env is reset with ``seed=seed + first_index + i`` at its first
            episode (then continues its own RNG, as Gymnasium's vector envs do); ``None``:
            Gymnasium's entropy. :meth:`set_seed` sets it again before the next full reset.
        first_index: the episode index of slot 0 (a worker's share of a larger batch: K workers
            of E/K slots with first_index = w·E/K draw what one env of E slots draws).
        max_episode_steps: passed to ``gymnasium.make`` (the ``TimeLimit``); ``None``: the
            registered limit.
        field: the config field named in errors.
        make_kwargs: further keyword arguments of ``gymnasium.make``.
    """

    _has_frame_skip = False  # we never set frame_skip (../shared/TORCHRL_NOTES.md)

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        *,
        dtype: torch.dtype = torch.float64,
        seed: int | None = None,
        first_index: int = 0,
        max_episode_steps: int | None = None,
        field: str = "env.id",
        make_kwargs: Mapping[str, Any] | None = None,
    ) -> None:
        if not isinstance(env_id, str) or not env_id:
            raise GymSpaceError(f"{field} must be a Gymnasium id (a non-empty string); got {env_id!r}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int; got {num_envs!r}")
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating torch dtype; got {dtype!r}")
        if isinstance(first_index, bool) or not isinstance(first_index, int) or first_index < 0:
            raise ValueError(f"first_index must be an int >= 0; got {first_index!r}")
        if max_episode_steps is not None and (isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, int) or max_episode_steps < 1):
            raise ValueError(f"max_episode_steps must be a positive int or None; got {max_episode_steps!r}")
        kwargs = dict(make_kwargs or {})
        if max_episode_steps is not None:
            kwargs["max_episode_steps"] = max_episode_steps
        first = _make_one(env_id, field, kwargs)
        envs = [first] + [_make_one(env_id, field, kwargs) for _ in range(num_envs - 1)]
        super().__init__(device="cpu", batch_size=torch.Size([num_envs]))
        self.env_id, self.num_envs, self.dtype, self.field = env_id, num_envs, dtype, field
        self.envs = envs
        action_space = first.action_space
        self.action_dtype = torch.from_numpy(np.zeros(0, dtype=action_space.dtype)).dtype
        self._np_action_dtype = action_space.dtype
        obs_dim = int(first.observation_space.shape[0])
        n = num_envs
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, obs_dim), dtype=dtype), shape=(n,)
        )
        low = torch.as_tensor(np.broadcast_to(action_space.low, action_space.shape).copy())
        high = torch.as_tensor(np.broadcast_to(action_space.high, action_space.shape).copy())
        self.action_spec = Bounded(
            low=low.expand(n, -1).to(self.action_dtype),
            high=high.expand(n, -1).to(self.action_dtype),
            shape=(n, low.shape[0]),
            dtype=self.action_dtype,
        )
        self.reward_spec = Unbounded(shape=(n, 1), dtype=dtype)
        self.full_done_spec = Composite(
            done=Categorical(2, shape=(n, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(n, 1), dtype=torch.bool),
            truncated=Categorical(2, shape=(n, 1), dtype=torch.bool),
            shape=(n,),
        )
        self.first_index = first_index
        self._seed: int | None = seed
        self._obs = np.zeros((n, obs_dim), dtype=np.float64)
        self._active = np.zeros(n, dtype=bool)
        self._fresh = False  # every slot reset and not stepped since
        self.resets = 0  # full resets that started episodes (lazy ones not counted)

    # ------------------------------------------------------------------ TorchRL hooks
    def _set_seed(self, seed: int | None) -> None:
        self._seed = seed
        self._fresh = False  # the next full reset draws from the new seed

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        full = mask is None or (bool(mask.all()) and not self._active.any())
        if full:
            if not self._fresh:
                seed, self._seed = self._seed, None
                for i, env in enumerate(self.envs):
                    obs, _ = env.reset(seed=None if seed is None else seed + self.first_index + i)
                    self._obs[i] = obs
                self.resets += 1
                self._fresh = True
            self._active[:] = True
        else:
            # Retire the slots whose episode ended: no second episode under the same θ.
            self._active &= ~mask.reshape(-1).numpy()
        false = torch.zeros(self.num_envs, 1, dtype=torch.bool)
        return TensorDict(
            {
                "observation": torch.from_numpy(self._obs.copy()).to(self.dtype),
                "done": false,
                "terminated": false.clone(),
                "truncated": false.clone(),
            },
            batch_size=self.batch_size,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get("action").detach().cpu().numpy().astype(self._np_action_dtype, copy=False)
        n = self.num_envs
        reward = np.zeros(n, dtype=np.float64)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        for i in np.flatnonzero(self._active):
            obs, r, term, trunc, _ = self.envs[i].step(actions[i])
            self._obs[i] = obs
            reward[i], terminated[i], truncated[i] = r, term, trunc
        self._fresh = False
        term_t = torch.from_numpy(terminated).unsqueeze(-1)
        trunc_t = torch.from_numpy(truncated).unsqueeze(-1)
        return TensorDict(
            {
                "observation": torch.from_numpy(self._obs.copy()).to(self.dtype),
                "reward": torch.from_numpy(reward).to(self.dtype).unsqueeze(-1),
                "done": term_t | trunc_t,
                "terminated": term_t,
                "truncated": trunc_t,
            },
            batch_size=self.batch_size,
        )

    # ------------------------------------------------------------------ misc
    @property
    def active(self) -> torch.Tensor:
        """``[E]`` bool: the slots whose current episode has not been retired."""
        return torch.from_numpy(self._active.copy())

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in getattr(self, "envs", ()):
            env.close()
        self.envs = []
        super().close(raise_if_closed=raise_if_closed)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(id={self.env_id!r}, num_envs={self.num_envs}, dtype={self.dtype})"


def make_gym_env(
    env_id: str,
    num_envs: int,
    *,
    dtype: torch.dtype = torch.float64,
    seed: int | None = None,
    first_index: int = 0,
    max_episode_steps: int | None = None,
    field: str = "env.id",
    **make_kwargs: Any,
) -> GymEpisodesEnv:
    """``num_envs`` in-process slots of the Gymnasium task ``env_id`` (:class:`GymEpisodesEnv`).

    Raises:
        GymSpaceError: ``env_id`` is unknown, or its action space is discrete, not a ``Box``, not
            floating or not 1-D; the message names ``field`` and the id.
    """
    return GymEpisodesEnv(
        env_id,
        num_envs,
        dtype=dtype,
        seed=seed,
        first_index=first_index,
        max_episode_steps=max_episode_steps,
        field=field,
        make_kwargs=make_kwargs,
    )

