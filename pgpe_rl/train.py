"""The training loop: sample θ → collect → store → loss → step ρ → evaluate → log → checkpoint.

Every method row of ``../shared/EXPERIMENTS.md`` is a config (``configs/algo/``); M independent trials run
as one batched computation (ρ of shape ``[M, d]``, M·N episodes per rollout).

Randomness is counter-based: each iteration re-seeds the θ sampler and the envs from
(seed, stream, iteration), so a run resumed from a checkpoint draws exactly what the
uninterrupted run drew, and evaluating more or less often does not change training.

Entry points: ``pgpe-train`` (console script) and ``recipes/train.py``, both Hydra apps over
``configs/``; :func:`train` for programmatic use with a :class:`~pgpe_rl.config.TrainConfig`.
"""

from __future__ import annotations

import functools
import glob
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NoReturn

import torch
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from pgpe_rl._seeding import derive_seed as _seed
from pgpe_rl._seeding import derived_generator as _gen
from pgpe_rl.checkpoint import CheckpointError, _list as _checkpoint_list, latest_checkpoint, save_checkpoint
from pgpe_rl.config import EPISODE_TASKS, ConfigError, TrainConfig, env_kwargs, explore_start, from_yaml, register_configs, to_yaml, validate

__all__ = ["TrainResult", "train", "check_config", "main", "ValidateFirst", "build_env", "build_features", "build_sharded_collector"]

DTYPE = torch.float64  # ρ, θ and the records; the envs run in env.dtype


@dataclass
class TrainResult:
    """What a run returns: per-trial evaluation curves and the final hyper-parameters."""

    run_dir: str
    eval_steps: torch.Tensor  # [E] iterations at which evaluations happened (0 = initial policy)
    expected_return: torch.Tensor  # [E, M] mean return of θ ~ p(θ|ρ) on test episodes
    mean_policy_return: torch.Tensor  # [E, M] mean return of θ = η (PGPE) / the mean action (REINFORCE)
    params: dict[str, torch.Tensor]  # eta/tau or mu/sigma, [M, ...]
    # the same at the iterations asked for with ``train(..., params_at=...)`` that this call ran
    params_at: dict[int, dict[str, torch.Tensor]] = field(default_factory=dict)


# ---------------------------------------------------------------------------- builders
def build_env(cfg_env: DictConfig, num_envs: int):
    """The task of ``env`` as a batched TorchRL env of ``num_envs`` parallel episodes."""
    dtype = getattr(torch, cfg_env.dtype)
    name = cfg_env.name
    if name == "toy":
        from pgpe_rl.envs import ToyEnv

        return ToyEnv(num_envs, dtype=dtype, seed=0)
    if name == "cartpole":
        from pgpe_rl.envs import CartPoleSwingUpEnv

        return CartPoleSwingUpEnv(num_envs, dtype=dtype, seed=0)
    if name == "mountain_car":
        from pgpe_rl.envs import MountainCarEnv

        kwargs = {} if cfg_env.force_bound is None else {"force_bound": cfg_env.force_bound}
        return MountainCarEnv(num_envs, dtype=dtype, seed=0, **kwargs)
    if name.startswith("reach_"):
        from pgpe_rl.envs import HumanoidReachEnv

        return HumanoidReachEnv(name.replace("_", "-"), num_envs=num_envs, dtype=dtype,
                                model=str(cfg_env.reach_model))
    if name == "gym":  # in this process, one episode per slot, retired when it ends (seeded per collection)
        return _gym_worker_env(cfg_env, num_envs)
    if name == "torchrl":  # your own EnvBase, from env.make's factory
        return _factory_worker_env(cfg_env, num_envs)
    raise ValueError(f"env.name={name!r} is not a known task")


def build_features(cfg_env: DictConfig, env) -> torch.nn.Module:
    """φ: the thesis' features of the task for ``features=auto``, else the one named."""
    from pgpe_rl.envs import CartPoleKernels, IdentityBiasFeatures, IdentityFeatures, MountainCarKernels

    kind = cfg_env.features
    if kind == "auto":
        auto = {"cartpole": "cartpole_kernels", "mountain_car": "mountain_car_kernels", "gym": "identity_bias",
                "torchrl": "identity_bias"}
        kind = auto.get(cfg_env.name, "identity")
    if kind == "cartpole_kernels":
        return CartPoleKernels()
    if kind == "mountain_car_kernels":
        return MountainCarKernels()
    obs_dim = int(env.full_observation_spec["observation"].shape[-1])
    return IdentityBiasFeatures(obs_dim) if kind == "identity_bias" else IdentityFeatures(obs_dim)


def _action_dim(env) -> int:
    return int(env.full_action_spec["action"].shape[-1])


def _reinforce_update(a: DictConfig, policy) -> torch.nn.Module:
    """The update module of the REINFORCE family for ``algo.update_rule``: a loss module (gradient:
    REINFORCE, -OB, IW-REINFORCE-OB; natural: eNAC, TIW-eNAC) or the EM updater (RWR, R³)."""
    from pgpe_rl.objectives import EpisodicNACLoss, GaussianReinforceLoss, RewardWeightedRegression

    if a.update_rule == "natural":
        return EpisodicNACLoss(policy, weighting=a.weighting, truncation=a.truncation, ridge=a.ridge)
    if a.update_rule == "em":
        return RewardWeightedRegression(
            policy, weighting=a.weighting, transform=a.reward_transform, beta=a.reward_beta, flatten=a.iw_flatten,
            truncation=a.truncation, ridge=a.ridge, sigma_per_step=a.sigma_per_step,
        )
    return GaussianReinforceLoss(
        policy, baseline=a.baseline, weighting=a.weighting, truncation=a.truncation,
        self_normalize=a.self_normalize, xi=a.xi, leave_one_out=a.leave_one_out,
    )


# ---------------------------------------------------------------------------- parallel collection
def _worker_policy(cfg_policy: DictConfig, features: torch.nn.Module, k: int):
    """The PGPE policy of ``policy`` over φ, built where a collection worker runs."""
    from pgpe_rl.policies import LinearPolicy, MLPPolicy

    if cfg_policy.kind == "mlp":
        return MLPPolicy(features, list(cfg_policy.hidden), action_dim=k, action_scale=cfg_policy.action_scale)
    return LinearPolicy(features, action_dim=k)


def _gym_worker_env(cfg_env: DictConfig, num_envs: int, first_index: int = 0):
    """The env of ``env.name=gym`` (this process' or a collection worker's): ``num_envs`` slots
    whose first is episode ``first_index`` (:func:`pgpe_rl.envs.make_gym_env`)."""
    from pgpe_rl.envs import make_gym_env

    return make_gym_env(cfg_env.id, num_envs, dtype=getattr(torch, cfg_env.dtype), seed=0, first_index=first_index,
                        max_episode_steps=cfg_env.max_episode_steps, field="env.id", **env_kwargs(cfg_env))


def _factory_worker_env(cfg_env: DictConfig, num_envs: int, first_index: int = 0):
    """The env of ``env.name=torchrl``: ``env.make``'s factory, ``num_envs`` slots from episode
    ``first_index`` (:func:`pgpe_rl.envs.make_factory_env`)."""
    from pgpe_rl.envs import make_factory_env

    return make_factory_env(cfg_env.make, num_envs, first_index, field="env.make", **env_kwargs(cfg_env))


def _episode_worker_env(cfg_env: DictConfig, num_envs: int, first_index: int = 0):
    """A worker's env of a task whose episodes may end early (``env.name`` in ``EPISODE_TASKS``)."""
    build = _gym_worker_env if cfg_env.name == "gym" else _factory_worker_env
    return build(cfg_env, num_envs, first_index)


def _shard_count(cfg: DictConfig) -> int:
    col = cfg.collector
    return col.workers if col.shards is None else col.shards


def build_sharded_collector(cfg: DictConfig, family: str):
    """The :class:`~pgpe_rl.collectors.ShardedCollector` of ``collector`` for this run, or
    ``None`` when one shard is collected in this process (``collector.workers=1``, the default).

    Its kinds: ``"train"`` (M·N episodes) and ``"eval"`` (M·2E, θ ~ p(θ|ρ) then θ = η) for PGPE;
    ``"train"``, ``"eval"`` (M·E, Gaussian) and ``"eval_mean"`` (M·E, the mean action) for
    REINFORCE. Everything it sends to its workers is picklable: partials over the env's config.
    """
    from pgpe_rl.collectors import CollectionKind, ShardedCollector

    col, shards = cfg.collector, _shard_count(cfg)
    if shards == 1 or cfg.env.name in EPISODE_TASKS:  # TorchRL's collectors (pgpe_rl.trainers.episode_task)
        return None
    m, n, e, t = cfg.trials, cfg.episodes, cfg.eval_episodes, cfg.env.horizon
    if family == "pgpe":
        policy = functools.partial(_worker_policy, cfg.policy)
        kinds = {"train": CollectionKind("linear", m * n, t, policy), "eval": CollectionKind("linear", m * 2 * e, t, policy)}
    else:
        kinds = {
            "train": CollectionKind("gaussian", m * n, t),
            "eval": CollectionKind("gaussian", m * e, t),
            "eval_mean": CollectionKind("linear", m * e, t),
        }
    return ShardedCollector(
        functools.partial(build_env, cfg.env), functools.partial(build_features, cfg.env), kinds,
        shards=shards, workers=col.workers, backend="serial" if col.workers == 1 else col.backend,
        retries=col.retries, ray_address=col.ray_address, ray_cpus_per_worker=col.ray_cpus_per_worker,
    )


def _start_tau(cfg: DictConfig, env, ell: int, tau0: float) -> float | torch.Tensor:
    """τ₀ of a PGPE run: ``tau0`` (``algo.explore.tau0`` or ``env.default_tau0``), or, where
    ``algo.explore.tau0`` is null and ``env.tau0_action_fraction`` is set, c·h_j/√ℓ per coordinate
    of the linear policy (:func:`pgpe_rl.trainers.episode_task.action_scaled_tau0`); a policy that
    is not linear, or an env without action bounds, keeps ``tau0``."""
    from pgpe_rl.collectors.torchrl_collect import action_bounds
    from pgpe_rl.trainers.episode_task import action_scaled_tau0

    c, x = cfg.env.tau0_action_fraction, cfg.algo.explore
    if c is None or x.tau0 is not None or cfg.policy.kind != "linear":
        return tau0
    low, high = action_bounds(env)
    if low is None:
        return tau0
    return action_scaled_tau0(c, low, high, ell, tau0, x.tau_floor)


# ---------------------------------------------------------------------------- the run
class _Run:
    """Everything built from one config: envs, features, ρ, the loss, the optimizers, the store,
    the options; one iteration is :meth:`iterate`, the loop around it :func:`train`."""

    def __init__(self, cfg: DictConfig, run_dir: str):
        from pgpe_rl.data import EpisodeStore
        from pgpe_rl.distributions import GaussianHyperPolicy, LinearGaussianPolicyParams
        from pgpe_rl.objectives import PGPELoss
        from pgpe_rl.policies import LinearPolicy, MLPPolicy
        from pgpe_rl.trainers import TauBounds, iteration_options

        self.cfg, self.run_dir = cfg, run_dir
        a, e, x = cfg.algo, cfg.env, cfg.algo.explore
        self.m, self.n, self.e = cfg.trials, cfg.episodes, cfg.eval_episodes
        self.family = a.family
        # env.name=gym on workers (collector.workers > 1 or backend=ray): each worker builds its
        # own env; this process keeps one env of one slot for the specs.
        from pgpe_rl.trainers.episode_task import remote_collection

        self.gym_remote = e.name in EPISODE_TASKS and remote_collection(cfg)
        self.train_env = build_env(e, 1 if self.gym_remote else self.m * self.n)
        # On a deterministic task (no random start, no noise: mountain car, the reach tasks) every
        # episode of the mean policy is the same episode: it is run once per trial, not e times.
        # Only pgpe_rl's own envs say so: a user's env is not asked (torchrl's SerialEnv forwards an
        # unknown attribute to its sub-envs and, before it is started, recurses without end).
        own = e.name not in EPISODE_TASKS
        self.mean_episodes = 1 if own and getattr(self.train_env, "deterministic", False) else self.e
        eval_slots = self.e + self.mean_episodes if self.family == "pgpe" else self.e  # per trial
        if e.name in EPISODE_TASKS:  # MuJoCo envs cost memory: the evaluation runs in rounds of ≤ N episodes
            from pgpe_rl.trainers.episode_task import eval_round

            eval_slots = eval_round(2 * self.e, self.n)
        self.eval_env = self.train_env if self.gym_remote else build_env(e, self.m * eval_slots)
        # the REINFORCE family's mean-action episodes; on a task whose episodes end early they run
        # in the evaluation env's rounds (EpisodeTaskCollection.evaluate)
        self.eval_env_mean = build_env(e, self.m * self.mean_episodes) if self.family == "reinforce" and e.name not in EPISODE_TASKS else None
        self.features = build_features(e, self.train_env)
        self.k = _action_dim(self.train_env)
        self.ell = int(self.features.out_features)
        # env.name=gym: episodes that end early, through TorchRL's collector
        self.episode_task = None
        lr = a.optim.lr if a.optim.lr is not None else e.default_lr
        tau0, eta0_std = explore_start(cfg)
        self.tau0: float | torch.Tensor = tau0  # PGPE: per coordinate with env.tau0_action_fraction
        init = _gen(cfg.seed, "init", 0)
        store = {"keep_trajectories": cfg.store.keep_trajectories, "memmap_dir": cfg.store.memmap_dir}
        if e.name in EPISODE_TASKS:  # θ per episode (PGPE), or the Gaussian policy over θ = M row-major
            from pgpe_rl.trainers.episode_task import EpisodeTaskCollection

            gaussian = self.family == "reinforce"
            self.episode_task = EpisodeTaskCollection(
                cfg, self.train_env, self.eval_env, self.features,
                (lambda k: LinearPolicy(self.features, action_dim=k, features_key="features")) if gaussian
                else (lambda k: _worker_policy(cfg.policy, self.features, k)),
                env_factory=functools.partial(_episode_worker_env, e), gaussian=gaussian,
            )
        if self.family == "pgpe":
            if cfg.policy.kind == "mlp":
                self.policy = MLPPolicy(self.features, list(cfg.policy.hidden), action_dim=self.k, action_scale=cfg.policy.action_scale)
            else:
                self.policy = LinearPolicy(self.features, action_dim=self.k)
            d = self.policy.param_dim
            eta0 = eta0_std * torch.randn(self.m, d, generator=init, dtype=DTYPE)
            tau0 = self.tau0 = _start_tau(cfg, self.train_env, self.ell, tau0)
            self.params = GaussianHyperPolicy(eta0, tau0, tau_floor=x.tau_floor)
            self.loss = PGPELoss(
                self.params, baseline=a.baseline, symmetric=a.symmetric, weighting=a.weighting, truncation=a.truncation,
                self_normalize=a.self_normalize, xi=a.xi, leave_one_out=a.leave_one_out, shaping=a.shaping, natural=a.natural,
                proposal=str(a.proposal), reuse_window=str(a.reuse_window),
            )
            tensors = [self.params.eta, self.params.tau]
            self.store = EpisodeStore(a.window, theta_dim=d, **store)
            # what the loss and the options read of the window (not the trajectories it may hold)
            self.window_keys = list(dict.fromkeys([*self.loss.in_keys, "return", "iteration"]))
        else:
            mu0 = eta0_std * torch.randn(self.m, self.ell, self.k, generator=init, dtype=DTYPE)
            self.params = LinearGaussianPolicyParams(mu0, tau0, sigma_floor=x.tau_floor)
            self.loss = _reinforce_update(a, self.params)
            tensors = [self.params.mu, self.params.sigma]
            self.store = EpisodeStore(a.window, **store)
            self.window_keys = None  # the REINFORCE family reads the trajectories: all of it
        # One optimizer over (location, scale), as the thesis steps ρ jointly; with
        # algo.optim.tau_lr the scale gets its own plain ascent step (as evotorch's PGPE does for
        # its stdev). RWR and R³ have none: their updater replaces (M, σ) in closed form.
        o = a.optim
        self.em = a.update_rule == "em"
        main, scale = (tensors, None) if o.tau_lr is None else (tensors[:1], tensors[1:])
        self.opts = [] if self.em else [self._optimizer(o, main, lr, tensors)]
        if scale is not None and not self.em:
            self.opts.append(torch.optim.SGD(scale, lr=o.tau_lr))
        self.schedulers = [torch.optim.lr_scheduler.ExponentialLR(opt, gamma=o.lr_decay) for opt in self.opts] if o.lr_decay < 1 else []
        self.bounds = TauBounds(o.tau_max_change)  # τ's floor (and its bound per iteration) after every step
        # the kept search of restarts is remapped across the observation normaliser's moves
        # (pgpe_rl.trainers.Restarts) where the policy is linear in the normalised observation
        norm = getattr(self.episode_task, "normalizer", None)
        if norm is not None and (cfg.policy.kind != "linear" or norm.clip is not None):
            norm = None
        # beyond the thesis, off by default; a restart widens τ back to the run's own τ₀
        self.options = [] if self.em else iteration_options(cfg, self.params, norm, self.k, tau0=self.tau0)
        self.eval_steps: list[int] = []
        self.eval_expected: list[torch.Tensor] = []
        self.eval_mean: list[torch.Tensor] = []
        # collector.workers > 1 (or shards > 1): the collections go through it, else the envs above
        self.sharded = build_sharded_collector(cfg, self.family)

    def option(self, name: str):
        """The option of that :attr:`~pgpe_rl.trainers.IterationOption.name`, or None if off."""
        return next((o for o in self.options if o.name == name), None)

    def shard_seeds(self, stream: str, it: int) -> list[int]:
        """One seed per shard of the collections. One shard: the stream's own seed (the envs above
        draw exactly what they drew before parallel collection existed); S shards: shard s of S has
        the stream ``"{stream}/{s}of{S}"``."""
        s = _shard_count(self.cfg)
        if s == 1:
            return [_seed(self.cfg.seed, stream, it)]
        return [_seed(self.cfg.seed, f"{stream}/{i}of{s}", it) for i in range(s)]

    def close(self) -> None:
        """Stop the collection workers, if any, and close the envs (a Gymnasium vector env keeps
        one process per episode until it is closed)."""
        if self.sharded is not None:
            self.sharded.close()
        if self.episode_task is not None:
            self.episode_task.close()
        for env in (self.train_env, self.eval_env, self.eval_env_mean):
            if env is not None and not env.is_closed:
                env.close()

    @staticmethod
    def _optimizer(o: DictConfig, tensors: list, lr: float, both: list) -> torch.optim.Optimizer:
        """The optimizer ``algo.optim.kind`` over ``tensors`` (``both``: the location and scale)."""
        from pgpe_rl.optim import ClipUp, FisherNormalizedAscent, NormalizedGradientAscent

        if o.kind == "trust_region":  # PGPE only (validate): both = [eta, tau]
            return FisherNormalizedAscent(both[0], both[1], lr=lr, trial_dims=1, step_tau=len(tensors) == 2,
                                         average=o.direction_average, separate_tau=o.separate_tau_step)
        if o.kind == "normalized":
            return NormalizedGradientAscent(tensors, lr=lr, trial_dims=1)
        if o.kind == "clipup":
            return ClipUp(tensors, lr=lr, momentum=o.momentum, max_speed=o.max_speed, trial_dims=1)
        if o.kind == "sgd":
            return torch.optim.SGD(tensors, lr=lr)
        return torch.optim.Adam(tensors, lr=lr)

    # -- one iteration ---------------------------------------------------------------------
    def collect(self, it: int):
        from pgpe_rl.collectors import collect_gaussian, collect_linear

        c = self.cfg
        sharded = self.sharded
        if sharded is None:
            self.train_env.set_seed(_seed(c.seed, "env", it))
        if self.family == "pgpe":
            g = _gen(c.seed, "theta", it)
            hp = self.params
            theta = hp.sample_symmetric(self.n // 2, g) if c.algo.symmetric else hp.sample(self.n, g)
            if self.episode_task is not None:
                return self.episode_task.collect(theta, it, eta=hp.eta.detach(), tau=hp.tau.detach())
            if sharded is not None:
                return sharded.linear("train", theta, env_seeds=self.shard_seeds("env", it), gamma=c.env.gamma,
                                      iteration=it, eta=hp.eta.detach(), tau=hp.tau.detach())
            return collect_linear(
                self.train_env, self.features, theta, horizon=c.env.horizon, gamma=c.env.gamma, iteration=it,
                eta=hp.eta.detach(), tau=hp.tau.detach(), policy=self.policy,
            )
        pol = self.params
        if self.episode_task is not None:
            return self.episode_task.collect_gaussian(pol.mu.detach(), pol.sigma.detach(), it, _gen(c.seed, "action", it))
        if sharded is not None:
            return sharded.gaussian("train", pol.mu.detach(), pol.sigma.detach(), env_seeds=self.shard_seeds("env", it),
                                    action_seeds=self.shard_seeds("action", it), gamma=c.env.gamma, iteration=it)
        return collect_gaussian(
            self.train_env, self.features, pol.mu.detach(), pol.sigma.detach(), horizon=c.env.horizon, gamma=c.env.gamma,
            iteration=it, generator=_gen(c.seed, "action", it),
        )

    def iterate(self, it: int):
        """Iteration ``it`` of the thesis (collect → store → loss → step), then the options that
        are switched on; returns the episodes and the diagnostics of the update."""
        batch = self.collect(it)  # θ ~ p(θ|ρ), one episode each
        self.store.add(batch.records)
        window = self.store.read(self.window_keys)  # the records the loss reuses (the last algo.window iterations)
        out = self.update(window)
        for option in self.options:
            out.update(option.after_step(self, batch.records, window, out))
        if self.episode_task is not None:
            out.update(self.refresh_normalizer())
        for sched in self.schedulers:  # algo.optim.lr_decay
            sched.step()
        return batch, out

    def update(self, window) -> dict[str, torch.Tensor]:
        """loss → step: the estimate on ``window`` and one step of ρ, τ (σ) within its bounds;
        RWR and R³ replace (M, σ) in closed form instead. Returns the loss's diagnostics and the
        τ clamps ``"clamped"`` [M]."""
        if self.em:  # it writes (M, σ) and clamps σ itself
            return dict(self.loss.step(window).items())
        self.bounds.begin(self.params)
        out = self.gradient(window)
        return {**out, "clamped": self.step()}

    def refresh_normalizer(self) -> dict[str, torch.Tensor]:
        """``env.normalize_obs``: apply the states seen so far to the observation map; when a
        trial's map moved more than ``env.normalizer_clear_shift``, the stored records (θ that
        meant another policy) are dropped. Returns ``normalizer_shift`` [M] (zeros without a
        normaliser)."""
        norm = self.episode_task.normalizer
        old = None if norm is None or not self.em else (norm.loc.clone(), norm.scale.clone())
        moved = self.episode_task.refresh()
        if moved is None:
            return {"normalizer_shift": torch.zeros(self.m, dtype=DTYPE)}
        if old is not None:
            self.remap_em_policy(*old, norm.loc, norm.scale)
        if float(moved.max()) > self.cfg.env.normalizer_clear_shift:
            self.store.empty()
        return {"normalizer_shift": moved}

    @torch.no_grad()
    def remap_em_policy(self, old_loc, old_scale, new_loc, new_scale) -> None:
        """RWR and R³ under a normaliser: the EM update is the weighted maximum-likelihood fit of
        the records' actions on their features, i.e. a policy of the map those records ran under.
        After the map moves, M is re-expressed exactly in the new one (W′ = diag(σ′/σ) W,
        b′ = b + Wᵀ(μ′ − μ)/σ, :func:`~pgpe_rl.envs.remap_linear_theta`), so the fitted policy
        acts as it was fitted; σ, the action noise, does not depend on the map. (Applied as is,
        M̂ fitted on identity-mapped states of InvertedPendulum, std ~0.05, acts on states scaled
        ~20× larger after the first refresh: the mean policy then fell within ~4 steps, session 38.)"""
        from pgpe_rl.envs import remap_linear_theta

        mu = self.params.mu
        theta = remap_linear_theta(mu.flatten(-2), old_loc, old_scale, new_loc, new_scale, mu.shape[-1])[0]
        mu.copy_(theta.unflatten(-1, mu.shape[-2:]))

    def gradient(self, window) -> dict[str, torch.Tensor]:
        """The loss of ``window`` at the current ρ, backpropagated into ρ's ``.grad``."""
        for opt in self.opts:
            opt.zero_grad(set_to_none=True)
        out = self.loss(window)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))  # TorchRL's convention
        loss.backward()
        grads = [p.grad for o in self.opts for g in o.param_groups for p in g["params"]]
        if not all(bool(torch.isfinite(g).all()) for g in grads if g is not None):
            raise FloatingPointError("the gradient of the loss is not finite; rho was not updated")
        return {k: v for k, v in out.items()}

    def step(self, active: torch.Tensor | None = None) -> torch.Tensor:
        """One step of every optimizer, then :class:`~pgpe_rl.trainers.TauBounds`; where
        ``active`` [M] is False the trial's parameters and per-trial optimizer state are restored
        (Adam's shared step count advances for all). Returns the clamps per trial."""
        if active is not None:
            params = [(p, p.detach().clone()) for p in self.params.parameters()]
            # optimizer state by (dict, key): optimizers may replace a state tensor, not write it
            state = [(st, key, v.clone()) for opt in self.opts for st in opt.state.values() for key, v in st.items()
                     if torch.is_tensor(v) and v.ndim >= 1 and v.shape[0] == self.m]
        for opt in self.opts:
            opt.step()
        clamped = self.bounds.clamp(self.params)
        if active is not None:

            def keep(t: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
                return torch.where(active.reshape(self.m, *([1] * (t.ndim - 1))), t, old)

            with torch.no_grad():
                for p, old in params:
                    p.copy_(keep(p, old))
                for st, key, old in state:
                    st[key] = keep(st[key], old)
            clamped = torch.where(active, clamped, torch.zeros_like(clamped))
        return clamped

    @torch.no_grad()
    def evaluate(self, it: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean return over fresh test episodes per trial: θ ~ p(θ|ρ) and θ = η (PGPE), or the
        Gaussian policy and its mean action (REINFORCE)."""
        from pgpe_rl.collectors import collect_gaussian, collect_linear

        c = self.cfg
        sharded = self.sharded
        if sharded is None:
            self.eval_env.set_seed(_seed(c.seed, "eval_env", it))
        if self.family == "pgpe":
            hp = self.params
            theta = hp.sample(self.e, _gen(c.seed, "eval_theta", it))
            both = torch.cat([theta, hp.eta.detach().unsqueeze(-2).expand_as(theta)], -2)
            if self.episode_task is not None:
                r = self.episode_task.evaluate(both, it)
                return r[..., : self.e].mean(-1), r[..., self.e :].mean(-1)
            if sharded is not None:  # the shards hold 2e episodes per trial whatever the task
                r = sharded.linear("eval", both, env_seeds=self.shard_seeds("eval_env", it), gamma=c.env.gamma, iteration=it).returns
            else:
                both = both[..., : self.e + self.mean_episodes, :]
                r = collect_linear(self.eval_env, self.features, both, horizon=c.env.horizon, gamma=c.env.gamma, iteration=it, policy=self.policy).returns
            return r[..., : self.e].mean(-1), r[..., self.e :].mean(-1)
        pol = self.params
        theta = pol.mu.flatten(-2).unsqueeze(-2).expand(self.m, self.e, self.ell * self.k)
        if self.episode_task is not None:  # the Gaussian policy's E episodes, then its mean action's E
            both = torch.cat([theta, theta], -2)
            r = self.episode_task.evaluate(both, it, sigma=pol.sigma, generator=_gen(c.seed, "eval_action", it))
            return r[..., : self.e].mean(-1), r[..., self.e :].mean(-1)
        if sharded is not None:
            r = sharded.gaussian("eval", pol.mu, pol.sigma, env_seeds=self.shard_seeds("eval_env", it),
                                 action_seeds=self.shard_seeds("eval_action", it), gamma=c.env.gamma, iteration=it).returns
            rm = sharded.linear("eval_mean", theta, env_seeds=self.shard_seeds("eval_env_mean", it), gamma=c.env.gamma, iteration=it).returns
            return r.mean(-1), rm.mean(-1)
        self.eval_env_mean.set_seed(_seed(c.seed, "eval_env_mean", it))
        theta = theta[..., : self.mean_episodes, :]
        r = collect_gaussian(self.eval_env, self.features, pol.mu, pol.sigma, horizon=c.env.horizon, gamma=c.env.gamma,
                             iteration=it, generator=_gen(c.seed, "eval_action", it)).returns
        rm = collect_linear(self.eval_env_mean, self.features, theta, horizon=c.env.horizon, gamma=c.env.gamma, iteration=it).returns
        return r.mean(-1), rm.mean(-1)

    def record_eval(self, step: int) -> dict[str, float]:
        exp, mean = self.evaluate(step)
        self.eval_steps.append(step)
        self.eval_expected.append(exp)
        self.eval_mean.append(mean)
        return {"eval/expected_return": exp.mean().item(), "eval/mean_policy_return": mean.mean().item()}

    def diagnostics(self, batch, out: dict[str, torch.Tensor], it: int) -> dict[str, float]:
        if self.family == "pgpe":
            loc, scale = self.params.eta.detach(), self.params.tau.detach()
        else:
            loc, scale = self.params.mu.detach().flatten(-2), self.params.sigma.detach()
        return {
            "train/return_mean": batch.returns.mean().item(),
            "train/return_max": batch.returns.max().item(),
            "train/episodes": float((it + 1) * self.n),
            "diag/eta_mean": loc.mean().item(),
            "diag/eta_norm": loc.norm(dim=-1).mean().item(),
            "diag/tau_mean": scale.mean().item(),
            "diag/tau_min": scale.min().item(),
            "diag/tau_clamped": float(out["clamped"].sum().item()),
            "diag/baseline": out["baseline"].mean().item(),
            "diag/ess": out["ess"].mean().item(),
            "diag/max_weight": out["max_weight"].max().item(),
            "diag/max_log_weight": out["max_log_weight"].max().item(),
            "diag/frac_truncated": out["frac_truncated"].mean().item(),
            "diag/grad_norm": out["grad_norm"].mean().item(),
            "diag/n_records": float(out["n_records"].item()),
            # trials restarted this iteration (algo.restart.patience; 0 without restarts)
            "diag/restarts": float(out["restarted"].sum().item()) if "restarted" in out else 0.0,
            **self.episode_diagnostics(batch, out),
        }

    def episode_diagnostics(self, batch, out: dict[str, torch.Tensor]) -> dict[str, float]:
        """The mean episode length (env.horizon where episodes have a fixed length) and the
        normaliser's largest move (0 without one)."""
        if self.episode_task is None:
            return {"train/episode_length": float(self.cfg.env.horizon), "diag/normalizer_shift": 0.0}
        return {
            "train/episode_length": batch.records["length"].to(DTYPE).mean().item(),
            "diag/normalizer_shift": out["normalizer_shift"].max().item(),
        }

    # -- state -----------------------------------------------------------------------------
    def state(self, history: list) -> dict[str, Any]:
        return {
            "config_yaml": to_yaml(self.cfg),
            "loss": dict(self.loss.state_dict()),
            "optimizer": [o.state_dict() for o in self.opts],
            "scheduler": [sc.state_dict() for sc in self.schedulers],
            "rng": {"torch": torch.get_rng_state()},
            "store": self.store.state_dict(),
            "options": {o.name: o.state_dict() for o in self.options},
            "episode_task": {} if self.episode_task is None else self.episode_task.state_dict(),
            "history": [[t, s, v] for t, s, v in history],
            "eval": {
                "steps": torch.tensor(self.eval_steps, dtype=torch.int64),
                "expected": torch.stack(self.eval_expected) if self.eval_expected else torch.zeros(0, self.m, dtype=DTYPE),
                "mean_policy": torch.stack(self.eval_mean) if self.eval_mean else torch.zeros(0, self.m, dtype=DTYPE),
            },
        }

    def load_state(self, state: dict[str, Any]) -> int:
        """Continue from a checkpoint's ``state``; returns the iteration it was written after."""
        self.loss.load_state_dict(state["loss"])
        for o, st in zip(self.opts, state["optimizer"], strict=True):
            o.load_state_dict(st)
        for sc, st in zip(self.schedulers, state["scheduler"], strict=True):
            sc.load_state_dict(st)
        torch.set_rng_state(state["rng"]["torch"])
        self.store.load_state_dict(state["store"], where="checkpoint")
        options = state.get("options")
        if options is None:  # a checkpoint from before the options were pieces: the restarts' state
            options = {"restart": state["restart"]} if "restart" in state else {}
        for option in self.options:
            if option.name in options:
                option.load_state_dict(options[option.name])
        if self.episode_task is not None:
            self.episode_task.load_state_dict(state.get("episode_task", {}))
        ev = state["eval"]
        self.eval_steps = [int(s) for s in ev["steps"]]
        self.eval_expected = list(ev["expected"].unbind(0))
        self.eval_mean = list(ev["mean_policy"].unbind(0))
        return int(state["iteration"])

    def current_params(self) -> dict[str, torch.Tensor]:
        """A copy of ρ (eta/tau) or of the REINFORCE policy's (mu/sigma), ``[M, ...]``."""
        return {k: v.detach().clone() for k, v in self.params.named_parameters()}

    def result(self, params_at: dict[int, dict[str, torch.Tensor]] | None = None) -> TrainResult:
        return TrainResult(
            self.run_dir,
            torch.tensor(self.eval_steps, dtype=torch.int64),
            torch.stack(self.eval_expected) if self.eval_expected else torch.zeros(0, self.m),
            torch.stack(self.eval_mean) if self.eval_mean else torch.zeros(0, self.m),
            self.current_params(),
            dict(params_at or {}),
        )


def _flat_hparams(cfg: DictConfig) -> dict[str, object]:
    out: dict[str, object] = {}

    def walk(node, prefix):
        for k, v in node.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                walk(v, key + ".")
            else:
                out[key] = "null" if v is None else v
    walk(OmegaConf.to_container(cfg, resolve=True, enum_to_str=True), "")
    return out


def _plot(run: _Run, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = run.result()
    x = res.eval_steps.to(torch.float64) * run.n
    fig, ax = plt.subplots(figsize=(6, 4))
    for y, label in ((res.expected_return, "expected return, θ ~ p(θ|ρ)"), (res.mean_policy_return, "mean policy")):
        y = y.to(torch.float64)
        mean = y.mean(-1)
        se = y.std(-1) / math.sqrt(y.shape[-1]) if y.shape[-1] > 1 else torch.zeros_like(mean)
        ax.plot(x, mean, label=label)
        ax.fill_between(x, mean - se, mean + se, alpha=0.25)
    ax.set_xlabel("training episodes per trial")
    ax.set_ylabel("return on test episodes")
    ax.set_title(f"{run.cfg.algo.name} on {run.cfg.env.name} ({run.m} trials, mean ± se)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


#: The checkpoint a ``resume=`` check read with ``keep_checkpoint``, for the run that follows in
#: this process (``pgpe-train`` checks the config, then runs: one read of a checkpoint whose store
#: may be large, not two). One entry, keyed by the run directory and the names, sizes and mtimes
#: of its checkpoint files: a directory changed in between is read again.
_CHECKED: dict[str, tuple[tuple, dict[str, Any]]] = {}


def _checkpoint_files(run_dir: str) -> tuple:
    return tuple((path, (st := os.stat(path)).st_size, st.st_mtime_ns) for _, path in _checkpoint_list(run_dir))


def _resume_state(run_dir: str, keep: bool = False) -> tuple[dict[str, Any], DictConfig]:
    """The newest checkpoint of the run ``resume=run_dir`` continues and its own config, validated
    (a check added since the run started applies to it as well). ``keep``: hold the state for the
    next call on the same unchanged directory (:data:`_CHECKED`), which takes it."""
    files = _checkpoint_files(run_dir)
    held = _CHECKED.pop(run_dir, None)
    state = held[1] if held is not None and held[0] == files else latest_checkpoint(run_dir)
    if state is None:
        raise FileNotFoundError(f"resume={run_dir!r}: no checkpoint in {os.path.join(run_dir, 'checkpoints')}")
    cfg = from_yaml(state["config_yaml"])
    validate(cfg)
    if keep:
        _CHECKED.clear()
        _CHECKED[run_dir] = (files, state)
    return state, cfg


def check_config(cfg: DictConfig | TrainConfig, keep_checkpoint: bool = False) -> DictConfig:
    """Every check a run makes of its config before it builds or writes anything: :func:`validate`,
    and with ``resume=<dir>`` a checkpoint in ``<dir>`` whose config validates. Returns the config
    the run will have (with ``resume``, the resumed run's own). ``pgpe-train`` calls it on every
    job's config before Hydra creates a directory (:class:`ValidateFirst`); :func:`train` makes the
    same checks. ``keep_checkpoint``: the checkpoint read for ``resume`` is held for the
    :func:`train` call that follows on the same directory, which then does not read it again (the
    directory unchanged: the files' names, sizes and mtimes)."""
    c = cfg if isinstance(cfg, DictConfig) else OmegaConf.structured(cfg)
    validate(c)
    if c.resume:
        return _resume_state(c.resume, keep=keep_checkpoint)[1]
    return c


def extend_resumed(cfg: DictConfig, state: dict[str, Any], changes: dict[str, Any] | None, run_dir: str = "<dir>") -> DictConfig:
    """The resumed run's config ``cfg`` with the ``changes`` :data:`RESUME_OVERRIDES` allow (None or
    empty: unchanged): ``iterations`` runs a finished run on to the new count (fewer than its
    checkpoint has finished is refused), ``logger.progress`` only shows or hides the bar."""
    if not changes:
        return cfg
    done = int(state["iteration"])
    iterations = changes.get("iterations", cfg.iterations)
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < done:
        raise ConfigError(
            f"iterations={iterations!r}: the run resume={run_dir} has finished {done} iterations; "
            f"with resume, iterations=N (N ≥ {done}) runs it on to N, and a smaller N would undo what it did"
        )
    cfg = cfg.copy()
    for key, value in changes.items():
        OmegaConf.update(cfg, key, value, merge=False)
    validate(cfg)
    return cfg


#: What the command line may set beside ``resume=<dir>`` (a resumed run keeps the config it was
#: started with): ``iterations``, to run a finished run on, and ``logger.progress``.
RESUME_OVERRIDES = ("iterations", "logger.progress")


def resume_overrides(overrides: Sequence[str]) -> dict[str, Any]:
    """The :data:`RESUME_OVERRIDES` among a resumed run's command-line ``overrides``, as
    ``{key: value}``; :class:`ConfigError` naming every other key, which a resumed run would not
    apply (before, they were dropped without a word)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = [o for o in OverridesParser.create().parse_overrides([str(o) for o in overrides]) if o.key_or_group != "resume"]
    other = [o.key_or_group for o in parsed if o.key_or_group not in RESUME_OVERRIDES]
    if other:
        raise ConfigError(
            f"{', '.join(other)}: resume=<dir> continues the run with the config it was started with "
            "(its config.yaml), so the command line's setting would not apply; drop it, or start a new run "
            "(beside resume only iterations=N, to run a finished run on to N iterations, and logger.progress)"
        )
    return {o.key_or_group: o.value() for o in parsed}


def _flat(cfg: DictConfig) -> dict[str, Any]:
    """``{dotted key: value}`` of a config's leaves (lists as values), unresolved."""
    out: dict[str, Any] = {}

    def walk(node: Any, prefix: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{prefix}{k}.")
        else:
            out[prefix[:-1]] = node

    walk(OmegaConf.to_container(cfg, resolve=False, enum_to_str=True), "")
    return out


_DEFAULTS: list[tuple[dict[str, Any], dict[str, Any]]] = []  # _default_configs' one result


def _default_configs() -> tuple[dict[str, Any], dict[str, Any]]:
    """The flat packaged config with no overrides (what ``compose("config")`` gives) and the schema's
    defaults (``TrainConfig()``): the values of a config that asks nothing of a resumed run.
    (Cached in a list, not functools.lru_cache: a launcher pickles ``python -m pgpe_rl.train``'s
    functions by value, and an lru_cache wrapper only by a reference to ``__main__``, which a
    worker cannot resolve.)"""
    if _DEFAULTS:
        return _DEFAULTS[0]
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.initialize import get_gh_backup, restore_gh_from_backup

    from pgpe_rl.config import register_configs

    register_configs()
    backup = get_gh_backup()  # a caller's own Hydra (an app, a compose context) is left as it was
    try:
        GlobalHydra.instance().clear()
        with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
            packaged = compose("config")
    finally:
        restore_gh_from_backup(backup)
    _DEFAULTS.append((_flat(packaged), _flat(OmegaConf.structured(TrainConfig))))
    return _DEFAULTS[0]


def _resume_request(asked: DictConfig, saved: DictConfig, changes: dict[str, Any], run_dir: str) -> dict[str, Any]:
    """What ``train(cfg)`` with ``cfg.resume`` asks of the resumed run beside ``changes`` (its
    ``iterations=``/``progress=`` arguments): the keys where ``cfg`` differs from the run's own
    config and is not at a default (the packaged config's or the schema's, which a config composed
    from ``resume=<dir>`` alone holds). ``iterations`` is taken as ``pgpe-train resume=<dir>
    iterations=N`` takes it, ``logger.progress`` too; any other such key is refused, naming it, as
    the command line refuses it (before session 44 the Python path dropped them without a word:
    ``episodes``, ``seed``, even ``iterations``)."""
    mine, theirs = _flat(asked), _flat(saved)
    different = [k for k, v in mine.items() if k not in ("resume", "out_dir") and (k not in theirs or theirs[k] != v)]
    if not different:
        return changes
    defaults = _default_configs()
    request = {k: mine[k] for k in different if all(k not in d or d[k] != mine[k] for d in defaults)}
    other = [k for k in request if k not in RESUME_OVERRIDES]
    if other:
        raise ConfigError(
            f"{', '.join(other)}: train(cfg) with cfg.resume={run_dir} continues the run with the config it was started with "
            "(its config.yaml), so cfg's setting would not apply; drop it, or start a new run (beside resume only "
            "iterations=N, to run a finished run on to N iterations, and logger.progress)"
        )
    for key, value in request.items():
        if key in changes and changes[key] != value:
            arg = "iterations" if key == "iterations" else "progress"
            raise ConfigError(f"{key}: cfg asks {value!r} and train({arg}=...) {changes[key]!r}; give one")
        changes = {**changes, key: value}
    return changes


def _prepare(cfg: DictConfig | TrainConfig, run_dir: str | None, iterations: int | None = None,
             progress: bool | None = None) -> tuple[DictConfig, dict[str, Any] | None, str]:
    """The run's config (with ``resume``, the resumed run's own, validated, run on to
    ``iterations`` if given), its checkpoint state (None for a new run) and its directory; nothing
    is built or written but the directory."""
    if not isinstance(cfg, DictConfig):
        cfg = OmegaConf.structured(cfg)
    validate(cfg)
    state = None
    if (iterations is not None or progress is not None) and not cfg.resume:
        raise ValueError("train(iterations=..., progress=...) change a resumed run (cfg.resume); a new run takes its config's")
    if cfg.resume:
        if run_dir is not None and os.path.abspath(run_dir) != os.path.abspath(cfg.resume):
            raise ValueError(f"run_dir={run_dir!r} and cfg.resume={cfg.resume!r}: a resumed run continues in its own "
                             "directory (cfg.resume); leave run_dir out")
        asked, run_dir = cfg, cfg.resume
        state, cfg = _resume_state(run_dir)  # it continues as configured
        changes = {"iterations": iterations, "logger.progress": progress}
        changes = _resume_request(asked, cfg, {k: v for k, v in changes.items() if v is not None}, run_dir)
        cfg = extend_resumed(cfg, state, changes, run_dir)
        for stale in glob.glob(os.path.join(run_dir, "checkpoints", ".*.tmp")):
            os.unlink(stale)  # a checkpoint write killed half-way
    run_dir = run_dir or cfg.out_dir
    if not run_dir:
        raise ValueError("no run directory: set out_dir (Hydra sets it to its output directory)")
    claim_run_dir(run_dir)  # one process per run directory (pgpe-train's callback may hold it already)
    try:
        if state is None:
            check_new_run_dir(run_dir)
    except RunDirectoryError:
        release_run_dir(run_dir)
        raise
    return cfg, state, run_dir


class RunDirectoryError(ValueError):
    """A new run pointed at a directory that holds another run's checkpoints."""


def check_new_run_dir(run_dir: str, field: str = "the run directory") -> None:
    """Refuse to start a new run in ``run_dir`` if it holds a run's checkpoints: the new run would
    overwrite them one by one, and where the old run went further, its newer checkpoints would stay
    beside the new run's and be the ones ``resume`` and ``load_policy`` read."""
    found = _checkpoint_list(run_dir)  # [] without a checkpoints/ directory
    if found:
        raise RunDirectoryError(
            f"{field} {run_dir} already holds a run (checkpoints of iterations {found[0][0]}-{found[-1][0]}); a new "
            f"run does not write over it: continue it with resume={run_dir}, or give the new run another directory"
        )


#: The file that marks a run directory as in use by one process (:func:`claim_run_dir`).
RUN_LOCK = ".pgpe_rl.lock"
_HELD: dict[str, int] = {}  # the run directories this process holds, and its pid (a forked child holds none)


def claim_run_dir(run_dir: str, field: str = "the run directory") -> None:
    """Take ``run_dir`` for this process, or refuse: one process per run directory.

    Two runs in one directory (two ``pgpe-train`` started in the same second get the same default
    ``outputs/<date>/<time>_<algo>_<env>``, or ``resume=<dir>`` while that run still goes) prune
    each other's checkpoints and write every TensorBoard (tag, step) twice. The claim is a file
    ``<run_dir>/.pgpe_rl.lock`` created exclusively and holding ``<host> <pid>``; it is removed
    when the run ends (:func:`release_run_dir`, also at exit). One left by a process that is gone
    (``kill -9``) is taken over. Claiming a directory this process holds already is a no-op.

    Raises:
        RunDirectoryError: another live process (or a process on another host) holds it.
    """
    import socket

    path = os.path.realpath(run_dir)
    if _HELD.get(path) == os.getpid():
        return
    if os.path.exists(path) and not os.path.isdir(path):
        raise RunDirectoryError(f"{field} {run_dir} is a file, not a directory: give the run a directory")
    os.makedirs(path, exist_ok=True)
    lock = os.path.join(path, RUN_LOCK)
    host, me = socket.gethostname(), os.getpid()
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                with open(lock) as f:
                    owner = f.read().split()
            except FileNotFoundError:
                continue  # released meanwhile
            if not _lock_is_stale(owner, host, me):
                raise RunDirectoryError(
                    f"{field} {run_dir} is in use by another run ({' pid '.join(owner) or 'unknown process'}): two runs in "
                    f"one directory would prune each other's checkpoints; wait for it to end, or give this run another "
                    f"directory (if no run uses it, delete {lock})"
                ) from None
            try:
                os.unlink(lock)  # left by a process that is gone
            except FileNotFoundError:
                pass
            continue
        with os.fdopen(fd, "w") as f:
            f.write(f"{host} {me}\n")
        break
    else:
        raise RunDirectoryError(f"{field} {run_dir}: could not take {lock} (another run is taking it)")
    if not _HELD:
        import atexit

        atexit.register(lambda: [release_run_dir(p) for p in list(_HELD)])
    _HELD[path] = me


def _lock_is_stale(owner: list[str], host: str, me: int) -> bool:
    """A lock of this host whose process is gone (or this very process's)."""
    if len(owner) != 2 or owner[0] != host or not owner[1].isdigit():
        return False  # another host's, or unreadable: not ours to judge
    pid = int(owner[1])
    if pid == me:
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False  # alive, another user's
    return False


def release_run_dir(run_dir: str) -> None:
    """Give ``run_dir`` back (:func:`claim_run_dir`); nothing if this process does not hold it."""
    import socket

    path = os.path.realpath(run_dir)
    if _HELD.pop(path, None) != os.getpid():
        return  # not held, or held by the parent of this forked process
    lock = os.path.join(path, RUN_LOCK)
    try:
        with open(lock) as f:
            if f.read().split() != [socket.gethostname(), str(os.getpid())]:
                return  # taken over meanwhile (a lock is only taken over from a process that is gone)
        os.unlink(lock)
    except FileNotFoundError:
        pass


class _Progress:
    """The console's progress bar (``logger.progress``), or nothing."""

    def __init__(self, cfg: DictConfig, start: int):
        self.bar = None
        if cfg.logger.progress:
            from tqdm import tqdm

            self.bar = tqdm(total=cfg.iterations, initial=start, desc=f"{cfg.algo.name} on {cfg.env.name}", unit="it", dynamic_ncols=True)

    def update(self, run: _Run) -> None:
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(eval=f"{run.eval_expected[-1].mean().item():.3f}", mean_policy=f"{run.eval_mean[-1].mean().item():.3f}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def train(cfg: DictConfig | TrainConfig, run_dir: str | None = None, params_at: Sequence[int] = (),
          iterations: int | None = None, progress: bool | None = None) -> TrainResult:
    """Run (or, with ``cfg.resume``, continue) one training run; returns its evaluation curves.

    With ``cfg.resume`` the run keeps the config it was started with; ``iterations`` (≥ the
    iterations its checkpoint has finished) runs it on to that many (``pgpe-train resume=<dir>
    iterations=N``). It then takes the same steps as a run started with ``iterations=N``
    (``algo.restart.keep_best``: it goes on from the search as it was, not from the best one the
    finished run ended on, whose evaluation stays in the history), but where
    ``algo.restart.skip_late`` held restarts near the first run's end. ``progress`` (with
    ``cfg.resume``): show or hide the progress bar, whatever the run was started with. Any other
    key of ``cfg`` that differs from the run's own config, and is not at the packaged or the
    schema's default, is refused naming it (``cfg.iterations`` is taken as ``iterations``).

    Each iteration: collect → store → loss → step (:meth:`_Run.iterate`, where the options of
    :mod:`pgpe_rl.trainers.options` act after the step) → evaluate → log → checkpoint. Every
    check of the config happens before any env, file or writer exists.

    ``params_at``: iterations (0 = the initial policy) whose parameters the result keeps in
    ``params_at`` besides the final ones, among those this call runs (a resumed call does not
    have the earlier ones). Copying them changes nothing else.

    torch's global RNG is seeded from ``cfg.seed`` for the run (its own stream, and restored from
    the checkpoint on resume), inside :func:`torch.random.fork_rng`: the caller's global RNG is
    left as it was, and anything in this process that draws from the global RNG (a custom env
    that calls ``torch.rand`` without a generator) draws the same numbers on every run of the
    same config.
    pgpe_rl's own draws all come from generators of their own streams.
    """
    cfg, state, run_dir = _prepare(cfg, run_dir, iterations, progress)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(_seed(int(cfg.seed), "torch_global"))
            return _train(cfg, state, run_dir, params_at)
    finally:
        release_run_dir(run_dir)


def _train(cfg: DictConfig, state: dict[str, Any] | None, run_dir: str, params_at: Sequence[int]) -> TrainResult:
    from pgpe_rl.monitoring import RunLogger
    from pgpe_rl.trainers.video import log_mean_policy_video

    run = _Run(cfg, run_dir)
    start = 0 if state is None else run.load_state(state)
    logger = RunLogger(run_dir, tensorboard=cfg.logger.tensorboard, csv_file=cfg.logger.csv,
                       history=[tuple(h) for h in state["history"]] if state else None)
    progress = None
    wanted, kept = {int(i) for i in params_at}, {}
    if start == 0 and 0 in wanted:
        kept[0] = run.current_params()
    try:
        logger.log_hparams(_flat_hparams(cfg))  # once per (re)written set of event files
        if state is None or to_yaml(cfg) != state["config_yaml"]:  # new, or a resumed run run on (iterations=N)
            with open(os.path.join(run_dir, "config.yaml"), "w") as f:
                f.write(to_yaml(cfg))
        if state is None:  # the initial policy's evaluation, checkpoint 0
            logger.log(run.record_eval(0), step=0)
            save_checkpoint(run_dir, run.state(logger.history), iteration=0)
        progress = _Progress(cfg, start)
        for it in range(start, cfg.iterations):
            batch, out = run.iterate(it)  # collect → store → loss → step (→ options)
            step = it + 1
            if step in wanted:
                kept[step] = run.current_params()
            scalars = run.diagnostics(batch, out, it)
            if step % cfg.eval_every == 0 or step == cfg.iterations:
                scalars.update(run.record_eval(step))  # evaluate on fresh episodes
            logger.log(scalars, step=step)
            log_mean_policy_video(run, logger, step)  # logger.video_every: a reach task's mean policy, as a GIF
            if step % cfg.checkpoint_every == 0 or step == cfg.iterations:
                logger.flush()
                save_checkpoint(run_dir, run.state(logger.history), iteration=step)
            progress.update(run)
    finally:
        if progress is not None:
            progress.close()
        logger.close()
        run.close()
    if cfg.logger.plot:
        _plot(run, os.path.join(run_dir, "learning_curve.png"))
    return run.result(kept)


register_configs()


def quiet_libraries() -> None:
    """Keep third-party INFO lines off the console of the Hydra apps.

    torchrl logs every growth of a LazyTensorStorage at INFO (it breaks the progress bar) and reads
    its level from RL_LOGGING_LEVEL when first imported (an explicit setting wins); Hydra sends
    INFO of every library to the console, where PyOpenGL (loaded by mujoco) announces a missing
    optional accelerator module.
    """
    import logging
    import warnings

    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)
    if not getattr(warnings.formatwarning, "_pgpe_rl", False):
        warnings.formatwarning = _console_warning_format(warnings.formatwarning)


def _console_warning_format(plain):
    """``warnings.formatwarning`` for the console scripts: pgpe_rl's own warnings as one line,
    ``<Category>: <message>``, which says what to do; before session 42 each came with the file,
    the line number and the source line that raised it (``log_mean_policy_video(run, logger,
    step)``), which a user of the command line has no use for. Other packages' warnings keep
    ``plain``'s form."""
    package = os.path.dirname(os.path.abspath(__file__)) + os.sep

    def formatwarning(message, category, filename, lineno, line=None):
        if os.path.abspath(str(filename)).startswith(package):
            return f"{category.__name__}: {message}\n"
        return plain(message, category, filename, lineno, line)

    formatwarning._pgpe_rl = True  # type: ignore[attr-defined]
    return formatwarning


def _job_config(config: DictConfig) -> DictConfig:
    """The config a Hydra job's task function receives: ``config`` without its ``hydra`` node."""
    from omegaconf import open_dict

    job = OmegaConf.create(OmegaConf.to_container(config, resolve=False))
    with open_dict(job):
        job.pop("hydra", None)
    return job


def _sweep_jobs(config: DictConfig) -> list[list[str]] | None:
    """The overrides of every job of a multirun, as Hydra's basic sweeper will launch them
    (``hydra.sweeper.params`` first, then the command line); ``None`` for another sweeper, whose
    jobs are only known as it runs (each is then checked by :func:`train`)."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser

    sweeper = config.hydra.sweeper
    if sweeper.get("_target_") != f"{BasicSweeper.__module__}.{BasicSweeper.__name__}":
        return None
    params = [f"{k}={v}" for k, v in (sweeper.get("params") or {}).items()]
    params += OmegaConf.to_container(config.hydra.overrides.task, resolve=False)
    loader = GlobalHydra.instance().config_loader()
    overrides = OverridesParser.create(config_loader=loader).parse_overrides(params)
    return [list(job) for batch in BasicSweeper.split_arguments(overrides, None) for job in batch]


# what check_config raises for a bad config: a value (ConfigError), resume=<dir> without a
# checkpoint, or with only unusable ones
_REFUSED = (ConfigError, FileNotFoundError, CheckpointError, RunDirectoryError)


def _refuse(err: Exception, job: list[str] | None = None) -> NoReturn:
    """Stop ``pgpe-train`` with the error alone on stderr and exit status 1, as Hydra does for a
    config it cannot compose. An exit, not an exception: Hydra turns a callback's exceptions into
    warnings and goes on to run the job."""
    where = f" (the multirun job {' '.join(job)})" if job else ""
    sys.stderr.write(f"{type(err).__name__}: {err}{where}\n"
                     "Nothing was written: the config is checked before any run directory is made.\n")
    raise SystemExit(1)


class ValidateFirst(Callback):
    """The Hydra callback of ``pgpe-train`` (``hydra.callbacks`` in ``configs/config.yaml``): the
    config of every job, a multirun's included, goes through :func:`check_config` before Hydra
    makes a run or sweep directory or writes a file, so that a bad config leaves nothing behind.
    ``resume=<dir>`` continues in ``<dir>``: Hydra's run directory becomes ``<dir>`` and Hydra
    writes no ``.hydra/`` there (the run's own config stays as it was saved)."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        from omegaconf import open_dict, read_write

        job = _job_config(config)
        try:
            saved = check_config(job, keep_checkpoint=True)  # the run that follows takes the checkpoint read here
            if job.resume:
                changes = resume_overrides(OmegaConf.to_container(config.hydra.overrides.task, resolve=False))
                extend_resumed(saved, _CHECKED[str(job.resume)][1], changes, str(job.resume))
            else:
                check_new_run_dir(str(job.out_dir or config.hydra.run.dir), "out_dir" if job.out_dir else "hydra.run.dir")
            # before Hydra writes .hydra/ there: a second run into the directory stops here
            field = "resume" if job.resume else "out_dir" if job.out_dir else "hydra.run.dir"
            claim_run_dir(str(job.resume or job.out_dir or config.hydra.run.dir), field)
        except _REFUSED as err:
            _refuse(err)
        if job.resume:
            # Hydra's run_job reads these after the callbacks, from this same config object
            with read_write(config.hydra), open_dict(config.hydra):
                config.hydra.run.dir = str(job.resume)
                config.hydra.output_subdir = None
        elif job.out_dir:
            # the run's one directory: Hydra's .hydra/ and log go there too, not into a second
            # directory under outputs/ (before session 41)
            with read_write(config.hydra), open_dict(config.hydra):
                config.hydra.run.dir = str(job.out_dir)

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        from hydra.core.global_hydra import GlobalHydra
        from omegaconf import open_dict

        loader = GlobalHydra.instance().config_loader()
        dirs: dict[str, list[str]] = {}
        for num, job in enumerate(_sweep_jobs(config) or []):
            try:
                sweep_cfg = loader.load_sweep_config(config, job)
                job_cfg = _job_config(sweep_cfg)
                if job_cfg.resume:  # what on_run_start checks of a resume: beside it only RESUME_OVERRIDES
                    validate(job_cfg)
                    state, saved = _resume_state(str(job_cfg.resume))
                    changes = resume_overrides(OmegaConf.to_container(sweep_cfg.hydra.overrides.task, resolve=False))
                    extend_resumed(saved, state, changes, str(job_cfg.resume))
                else:
                    check_config(job_cfg)
                if not job_cfg.resume:
                    with open_dict(sweep_cfg):
                        sweep_cfg.hydra.job.num = num  # as Hydra's launcher sets it
                    where = str(job_cfg.out_dir or os.path.join(sweep_cfg.hydra.sweep.dir, str(sweep_cfg.hydra.sweep.subdir)))
                    if where in dirs and job_cfg.out_dir:
                        raise RunDirectoryError(
                            f"out_dir={job_cfg.out_dir} puts the jobs {' '.join(dirs[where])} and {' '.join(job)} in one "
                            "directory: the second would overwrite the first; a sweep gives each job its own "
                            "(drop out_dir, or make it differ per job, e.g. with ${hydra.job.num})"
                        )
                    if where in dirs:
                        raise RunDirectoryError(
                            f"hydra.sweep.subdir={OmegaConf.to_container(config.hydra.sweep)['subdir']!r} puts the jobs "
                            f"{' '.join(dirs[where])} and {' '.join(job)} in one directory {where}: the second would "
                            "overwrite the first; make it differ per job (e.g. with ${hydra.job.num})"
                        )
                    dirs[where] = job
                    check_new_run_dir(where, "out_dir" if job_cfg.out_dir else "hydra.sweep.dir/subdir")
            except _REFUSED as err:
                _refuse(err, job)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def main() -> None:
    """Console script ``pgpe-train``: the Hydra app over the packaged ``configs/``. Every job's
    config is checked (:class:`ValidateFirst`, :func:`check_config`) before Hydra creates its
    directory."""
    import sys

    import hydra

    from pgpe_rl._optional import check_launcher

    try:  # before Hydra, which would only say that hydra/launcher/<name> is not a config
        check_launcher(sys.argv[1:])
    except ModuleNotFoundError as err:
        print(f"ModuleNotFoundError: {err}", file=sys.stderr)
        raise SystemExit(1) from None
    quiet_libraries()

    @hydra.main(config_path="pkg://pgpe_rl.configs", config_name="config", version_base="1.3")
    def _app(cfg: DictConfig) -> None:
        from hydra.core.hydra_config import HydraConfig

        run_dir = cfg.out_dir or HydraConfig.get().runtime.output_dir
        changes = resume_overrides(HydraConfig.get().overrides.task) if cfg.resume else {}
        try:
            res = train(cfg, run_dir=None if cfg.resume else run_dir, iterations=changes.get("iterations"),
                        progress=changes.get("logger.progress"))
        except KeyboardInterrupt:
            _interrupted(str(cfg.resume or run_dir))
        # a resumed run has its own config, not the command line's defaults
        run_cfg = _saved_config(res.run_dir) if cfg.resume else cfg
        first, last = res.expected_return[0].mean().item(), res.expected_return[-1].mean().item()
        print(f"{run_cfg.algo.name} on {run_cfg.env.name}: eval expected return {first:.3f} -> {last:.3f} "
              f"({_count(res.expected_return.shape[-1], 'trial')}); run directory {res.run_dir}")

    _app()


def _interrupted(run_dir: str) -> NoReturn:
    """Ctrl-C: say what the run directory keeps and how to go on, instead of a traceback; exit
    status 130, as a shell gives a command stopped by SIGINT. A checkpoint write that was cut
    short left its temporary file only, which the resumed run removes."""
    import glob

    done = sorted(glob.glob(os.path.join(run_dir, "checkpoints", "ckpt_*.pt")))
    if done:
        it = int(os.path.basename(done[-1])[len("ckpt_"):-len(".pt")])
        sys.stderr.write(f"Interrupted. {run_dir} keeps the checkpoint of iteration {it}; continue the run with\n"
                         f"    pgpe-train resume={run_dir}\n")
    else:
        sys.stderr.write(f"Interrupted before the first checkpoint: {run_dir} holds nothing to resume.\n")
    raise SystemExit(130)


def _saved_config(run_dir: str) -> DictConfig:
    """The config a run was started with, as :func:`train` saved it in ``run_dir``."""
    with open(os.path.join(run_dir, "config.yaml")) as f:
        return from_yaml(f.read())


if __name__ == "__main__":
    main()
