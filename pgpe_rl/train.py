"""The training loop: sample θ → collect → store → loss → update ρ → evaluate → log → checkpoint.

Every method row of ``EXPERIMENTS.md`` is a config (``configs/algo/``); M independent trials run
as one batched computation (ρ of shape ``[M, d]``, M·N episodes per rollout).

Randomness is counter-based: each iteration re-seeds the θ sampler and the envs from
(seed, stream, iteration), so a run resumed from a checkpoint draws exactly what the
uninterrupted run drew, and evaluating more or less often does not change training.

Entry points: ``pgpe-train`` (console script) and ``recipes/train.py``, both Hydra apps over
``configs/``; :func:`train` for programmatic use with a :class:`~pgpe_rl.config.TrainConfig`.
"""

from __future__ import annotations

import glob
import math
import os
import sys
from dataclasses import dataclass
from typing import Any, NoReturn

import torch
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from pgpe_rl._seeding import derive_seed as _seed
from pgpe_rl._seeding import derived_generator as _gen
from pgpe_rl.checkpoint import CheckpointError, latest_checkpoint, save_checkpoint
from pgpe_rl.config import ConfigError, TrainConfig, from_yaml, register_configs, to_yaml, validate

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

        return HumanoidReachEnv(name.replace("_", "-"), num_envs=num_envs, dtype=dtype)
    if name == "gym":
        from torchrl.envs import GymEnv

        # a Gymnasium vector env: batch [num_envs], one fixed-length episode per entry
        return GymEnv(cfg_env.gym_id, num_envs=num_envs)
    raise ValueError(f"env.name={name!r} is not a known task")


def build_features(cfg_env: DictConfig, env) -> torch.nn.Module:
    """φ: the thesis' features of the task for ``features=auto``, else the one named."""
    from pgpe_rl.envs import CartPoleKernels, IdentityFeatures, MountainCarKernels

    kind = cfg_env.features
    if kind == "auto":
        kind = {"cartpole": "cartpole_kernels", "mountain_car": "mountain_car_kernels"}.get(cfg_env.name, "identity")
    if kind == "cartpole_kernels":
        return CartPoleKernels()
    if kind == "mountain_car_kernels":
        return MountainCarKernels()
    obs_dim = env.full_observation_spec["observation"].shape[-1]
    return IdentityFeatures(obs_dim)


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
    import functools

    from pgpe_rl.collectors import CollectionKind, ShardedCollector

    col, shards = cfg.collector, _shard_count(cfg)
    if shards == 1:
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


# ---------------------------------------------------------------------------- the run
class _Run:
    """Everything built from one config; the loop lives in :meth:`iterate`."""

    def __init__(self, cfg: DictConfig, run_dir: str):
        from pgpe_rl.data import EpisodeStore
        from pgpe_rl.distributions import GaussianHyperPolicy, LinearGaussianPolicyParams
        from pgpe_rl.objectives import PGPELoss
        from pgpe_rl.policies import LinearPolicy, MLPPolicy

        self.cfg, self.run_dir = cfg, run_dir
        a, e = cfg.algo, cfg.env
        self.m, self.n, self.e = cfg.trials, cfg.episodes, cfg.eval_episodes
        self.family = a.family
        self.train_env = build_env(e, self.m * self.n)
        self.eval_env = build_env(e, self.m * (2 * self.e if self.family == "pgpe" else self.e))
        self.eval_env_mean = build_env(e, self.m * self.e) if self.family == "reinforce" else None
        self.features = build_features(e, self.train_env)
        self.k = _action_dim(self.train_env)
        self.ell = int(self.features.out_features)
        lr = a.lr if a.lr is not None else e.default_lr
        init = _gen(cfg.seed, "init", 0)
        if self.family == "pgpe":
            if cfg.policy.kind == "mlp":
                self.policy = MLPPolicy(self.features, list(cfg.policy.hidden), action_dim=self.k, action_scale=cfg.policy.action_scale)
            else:
                self.policy = LinearPolicy(self.features, action_dim=self.k)
            d = self.policy.param_dim
            eta0 = a.eta0_std * torch.randn(self.m, d, generator=init, dtype=DTYPE)
            self.params = GaussianHyperPolicy(eta0, a.tau0, tau_floor=a.tau_floor)
            self.loss = PGPELoss(
                self.params, baseline=a.baseline, symmetric=a.symmetric, weighting=a.weighting, truncation=a.truncation,
                self_normalize=a.self_normalize, xi=a.xi, leave_one_out=a.leave_one_out, shaping=a.shaping, natural=a.natural,
            )
            tensors = [self.params.eta, self.params.tau]
            self.store = EpisodeStore(a.window, theta_dim=d)
        else:
            mu0 = a.eta0_std * torch.randn(self.m, self.ell, self.k, generator=init, dtype=DTYPE)
            self.params = LinearGaussianPolicyParams(mu0, a.tau0, sigma_floor=a.tau_floor)
            self.loss = _reinforce_update(a, self.params)
            tensors = [self.params.mu, self.params.sigma]
            self.store = EpisodeStore(a.window)
        # One optimizer over (location, scale), as the thesis steps ρ jointly; with algo.tau_lr the
        # scale gets its own plain ascent step (as evotorch's PGPE does for its stdev). RWR and R³
        # have none: their updater replaces (M, σ) in closed form.
        self.em = a.update_rule == "em"
        main, scale = (tensors, None) if a.tau_lr is None else (tensors[:1], tensors[1:])
        self.opts = [] if self.em else [self._optimizer(a, main, lr, tensors)]
        if scale is not None and not self.em:
            self.opts.append(torch.optim.SGD(scale, lr=a.tau_lr))
        self.schedulers = [torch.optim.lr_scheduler.ExponentialLR(o, gamma=a.lr_decay) for o in self.opts] if a.lr_decay < 1 else []
        self.eval_steps: list[int] = []
        self.eval_expected: list[torch.Tensor] = []
        self.eval_mean: list[torch.Tensor] = []
        # algo.restart_patience: per trial, the best sampled return and the iterations since it rose
        self.best_return = torch.full((self.m,), -math.inf, dtype=DTYPE)
        self.stale = torch.zeros(self.m, dtype=torch.int64)
        # algo.restart_keep_best: the best ended search per trial (score, η, τ); score −∞: none yet
        self.incumbent: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        if self.family == "pgpe":
            self.incumbent = (torch.full((self.m,), -math.inf, dtype=DTYPE), self.params.eta.detach().clone(),
                              self.params.tau.detach().clone())
        # collector.workers > 1 (or shards > 1): the collections go through it, else the envs above
        self.sharded = build_sharded_collector(cfg, self.family)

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
        for env in (self.train_env, self.eval_env, self.eval_env_mean):
            if env is not None and not env.is_closed:
                env.close()

    @staticmethod
    def _optimizer(a: DictConfig, tensors: list, lr: float, both: list) -> torch.optim.Optimizer:
        from pgpe_rl.optim import ClipUp, FisherNormalizedAscent, NormalizedGradientAscent

        if a.optimizer == "trust_region":  # PGPE only (validate): both = [eta, tau]
            return FisherNormalizedAscent(both[0], both[1], lr=lr, trial_dims=1, step_tau=len(tensors) == 2)
        if a.optimizer == "normalized":
            return NormalizedGradientAscent(tensors, lr=lr, trial_dims=1)
        if a.optimizer == "clipup":
            return ClipUp(tensors, lr=lr, momentum=a.momentum, max_speed=a.max_speed, trial_dims=1)
        if a.optimizer == "sgd":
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
            if sharded is not None:
                return sharded.linear("train", theta, env_seeds=self.shard_seeds("env", it), gamma=c.env.gamma,
                                      iteration=it, eta=hp.eta.detach(), tau=hp.tau.detach())
            return collect_linear(
                self.train_env, self.features, theta, horizon=c.env.horizon, gamma=c.env.gamma, iteration=it,
                eta=hp.eta.detach(), tau=hp.tau.detach(), policy=self.policy,
            )
        pol = self.params
        if sharded is not None:
            return sharded.gaussian("train", pol.mu.detach(), pol.sigma.detach(), env_seeds=self.shard_seeds("env", it),
                                    action_seeds=self.shard_seeds("action", it), gamma=c.env.gamma, iteration=it)
        return collect_gaussian(
            self.train_env, self.features, pol.mu.detach(), pol.sigma.detach(), horizon=c.env.horizon, gamma=c.env.gamma,
            iteration=it, generator=_gen(c.seed, "action", it),
        )

    def update(self, records) -> dict[str, torch.Tensor]:
        """Store the new records and step ρ on the window; with ``algo.updates_per_iteration`` = K
        > 1, K steps on the same window (importance weighting only), each with the weights of the
        current ρ. Returns the loss diagnostics of the first step and the τ clamps of all."""
        self.store.add(records)
        window = self.store.read()
        if self.em:  # a closed-form EM update (RWR, R³): it writes (M, σ) and clamps σ
            return dict(self.loss.step(window).items())
        a = self.cfg.algo
        # algo.tau_max_change bounds τ's relative change over the whole iteration, however many
        # steps it takes (with one step: per update, as evotorch's stdev_max_change)
        start = self.params.tau.detach().clone() if self.family == "pgpe" else None
        out = self._loss(window)
        clamped = self._step(start)
        # Beyond the thesis (algo.updates_per_iteration, off by default): importance weights make
        # the estimate consistent at any ρ, not only at the ρ′ that drew the records, so the same
        # window supports further steps, each re-weighted at the ρ it starts from (as PPO's epochs
        # do for a policy). A trial stops once its ESS falls below algo.min_ess · n (the window
        # no longer carries information about the new ρ).
        for _ in range(1, a.updates_per_iteration):
            inner = self._loss(window)
            active = torch.ones(self.m, dtype=torch.bool)
            if a.min_ess is not None:
                active = inner["ess"].reshape(self.m) >= a.min_ess * float(inner["n_records"])
            if not bool(active.any()):
                break
            clamped = clamped + self._step(start, None if bool(active.all()) else active)
        if a.explore_growth is not None and self.family == "pgpe":
            # Beyond the thesis (algo.explore_growth, off by default): on a plateau of equal
            # returns the gradient is exactly zero; widen p(θ|ρ) instead of resampling it as is.
            from pgpe_rl.estimators import plateau_tau_growth

            used = records if a.weighting == "none" else window
            with torch.no_grad():
                tau, _ = plateau_tau_growth(self.params.tau.detach(), used["return"].reshape(self.m, -1), a.explore_growth,
                                            a.explore_tau_max)
                self.params.tau.copy_(tau)
        restarted = back = None
        if a.restart_patience is not None and self.family == "pgpe":
            # Beyond the thesis (algo.restart_patience, off by default): where the best sampled
            # return has not risen for that many iterations, widen τ back to τ₀ around η.
            # With algo.restart_eta a fresh η (a new search, judged against its own best); with
            # algo.restart_keep_best the best ended search is kept, and the run ends on it where
            # the last search (its score: this iteration's mean return) has not done better.
            from pgpe_rl.estimators import keep_best_search, stagnation_restart

            fresh_returns = records["return"].reshape(self.m, -1)
            it = int(records["iteration"].reshape(-1)[0])
            with torch.no_grad():
                # ρ as the search ends, before a restart replaces it (only kept with restart_keep_best)
                ended = ((fresh_returns.mean(-1), self.params.eta.detach().clone(), self.params.tau.detach().clone())
                         if a.restart_keep_best else None)
                tau, self.best_return, self.stale, restarted = stagnation_restart(
                    self.params.tau.detach(), self.best_return, self.stale, fresh_returns, a.restart_patience, a.tau0,
                    reset_best=a.restart_eta)
                self.params.tau.copy_(tau)
                if a.restart_eta and bool(restarted.any()):
                    fresh = a.eta0_std * torch.randn(self.params.eta.shape, generator=_gen(self.cfg.seed, "restart", it), dtype=DTYPE)
                    self.params.eta.copy_(torch.where(restarted.unsqueeze(-1), fresh, self.params.eta.detach()))
                if a.restart_keep_best:
                    self.incumbent = keep_best_search(self.incumbent, ended, restarted)
                    if it == self.cfg.iterations - 1:  # the last update: end on the best search
                        last = torch.where(restarted, torch.full_like(ended[0], -math.inf), ended[0])
                        back = self.incumbent[0] > last
                        self.params.eta.copy_(torch.where(back.unsqueeze(-1), self.incumbent[1], self.params.eta.detach()))
                        self.params.tau.copy_(torch.where(back.unsqueeze(-1), self.incumbent[2], self.params.tau.detach()))
        for sched in self.schedulers:
            sched.step()
        out = {**{k: v for k, v in out.items()}, "clamped": clamped}
        if restarted is not None:
            out["restarted"] = restarted
        if back is not None:
            out["ended_on_best"] = back  # the last update: trials sent back to their best search
        return out

    def _loss(self, window):
        for opt in self.opts:
            opt.zero_grad(set_to_none=True)
        out = self.loss(window)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))  # TorchRL's convention
        loss.backward()
        grads = [p.grad for o in self.opts for g in o.param_groups for p in g["params"]]
        if not all(bool(torch.isfinite(g).all()) for g in grads if g is not None):
            raise FloatingPointError("the gradient of the loss is not finite; rho was not updated")
        return out

    def _step(self, start: torch.Tensor | None, active: torch.Tensor | None = None) -> torch.Tensor:
        """One step of every optimizer, the bound on τ's change from ``start`` (the τ the iteration
        began with) and the τ (σ) floor; where ``active`` [M] is False the
        trial's parameters and per-trial optimizer state are restored (Adam's shared step count
        advances for all). Returns the clamps per trial."""
        if active is not None:
            params = [(p, p.detach().clone()) for p in self.params.parameters()]
            # optimizer state by (dict, key): optimizers may replace a state tensor, not write it
            state = [(st, key, v.clone()) for opt in self.opts for st in opt.state.values() for key, v in st.items()
                     if torch.is_tensor(v) and v.ndim >= 1 and v.shape[0] == self.m]
        if self.family == "pgpe":
            for opt in self.opts:
                opt.step()
            clamped = self.params.clamp_tau_(start, self.cfg.algo.tau_max_change)
        else:
            for opt in self.opts:
                opt.step()
            clamped = self.params.clamp_sigma_()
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
            if sharded is not None:
                r = sharded.linear("eval", both, env_seeds=self.shard_seeds("eval_env", it), gamma=c.env.gamma, iteration=it).returns
            else:
                r = collect_linear(self.eval_env, self.features, both, horizon=c.env.horizon, gamma=c.env.gamma, iteration=it, policy=self.policy).returns
            return r[..., : self.e].mean(-1), r[..., self.e :].mean(-1)
        pol = self.params
        theta = pol.mu.flatten(-2).unsqueeze(-2).expand(self.m, self.e, self.ell * self.k)
        if sharded is not None:
            r = sharded.gaussian("eval", pol.mu, pol.sigma, env_seeds=self.shard_seeds("eval_env", it),
                                 action_seeds=self.shard_seeds("eval_action", it), gamma=c.env.gamma, iteration=it).returns
            rm = sharded.linear("eval_mean", theta, env_seeds=self.shard_seeds("eval_env_mean", it), gamma=c.env.gamma, iteration=it).returns
            return r.mean(-1), rm.mean(-1)
        self.eval_env_mean.set_seed(_seed(c.seed, "eval_env_mean", it))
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
            # trials restarted this iteration (algo.restart_patience; 0 without restarts)
            "diag/restarts": float(out["restarted"].sum().item()) if "restarted" in out else 0.0,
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
            "restart": {"best_return": self.best_return.clone(), "stale": self.stale.clone(),
                        **({"incumbent": [t.clone() for t in self.incumbent]} if self.incumbent is not None else {})},
            "history": [[t, s, v] for t, s, v in history],
            "eval": {
                "steps": torch.tensor(self.eval_steps, dtype=torch.int64),
                "expected": torch.stack(self.eval_expected) if self.eval_expected else torch.zeros(0, self.m, dtype=DTYPE),
                "mean_policy": torch.stack(self.eval_mean) if self.eval_mean else torch.zeros(0, self.m, dtype=DTYPE),
            },
        }

    def load_state(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        for o, st in zip(self.opts, state["optimizer"], strict=True):
            o.load_state_dict(st)
        for sc, st in zip(self.schedulers, state["scheduler"], strict=True):
            sc.load_state_dict(st)
        torch.set_rng_state(state["rng"]["torch"])
        self.store.load_state_dict(state["store"], where="checkpoint")
        if "restart" in state:
            self.best_return = state["restart"]["best_return"].clone()
            self.stale = state["restart"]["stale"].clone()
            if "incumbent" in state["restart"]:
                self.incumbent = tuple(t.clone() for t in state["restart"]["incumbent"])
        ev = state["eval"]
        self.eval_steps = [int(s) for s in ev["steps"]]
        self.eval_expected = list(ev["expected"].unbind(0))
        self.eval_mean = list(ev["mean_policy"].unbind(0))

    def result(self) -> TrainResult:
        params = {k: v.detach().clone() for k, v in self.params.named_parameters()}
        return TrainResult(
            self.run_dir,
            torch.tensor(self.eval_steps, dtype=torch.int64),
            torch.stack(self.eval_expected) if self.eval_expected else torch.zeros(0, self.m),
            torch.stack(self.eval_mean) if self.eval_mean else torch.zeros(0, self.m),
            params,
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
    walk(OmegaConf.to_container(cfg, resolve=True), "")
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


def _resume_state(run_dir: str) -> tuple[dict[str, Any], DictConfig]:
    """The newest checkpoint of the run ``resume=run_dir`` continues and its own config, validated
    (a check added since the run started applies to it as well)."""
    state = latest_checkpoint(run_dir)
    if state is None:
        raise FileNotFoundError(f"resume={run_dir!r}: no checkpoint in {os.path.join(run_dir, 'checkpoints')}")
    cfg = from_yaml(state["config_yaml"])
    validate(cfg)
    return state, cfg


def check_config(cfg: DictConfig | TrainConfig) -> DictConfig:
    """Every check a run makes of its config before it builds or writes anything: :func:`validate`,
    and with ``resume=<dir>`` a checkpoint in ``<dir>`` whose config validates. Returns the config
    the run will have (with ``resume``, the resumed run's own). ``pgpe-train`` calls it on every
    job's config before Hydra creates a directory (:class:`ValidateFirst`); :func:`train` makes the
    same checks."""
    c = cfg if isinstance(cfg, DictConfig) else OmegaConf.structured(cfg)
    validate(c)
    if c.resume:
        return _resume_state(c.resume)[1]
    return c


def train(cfg: DictConfig | TrainConfig, run_dir: str | None = None) -> TrainResult:
    """Run (or, with ``cfg.resume``, continue) one training run; returns its evaluation curves.

    Every check of the config happens before any env, file or writer exists.
    """
    if not isinstance(cfg, DictConfig):
        cfg = OmegaConf.structured(cfg)
    validate(cfg)
    state = None
    if cfg.resume:
        run_dir = cfg.resume
        state, cfg = _resume_state(run_dir)  # the run's own config, validated; it continues as configured
        for stale in glob.glob(os.path.join(run_dir, "checkpoints", ".*.tmp")):
            os.unlink(stale)  # a checkpoint write killed half-way
    run_dir = run_dir or cfg.out_dir
    if not run_dir:
        raise ValueError("no run directory: set out_dir (Hydra sets it to its output directory)")
    from pgpe_rl.monitoring import RunLogger

    os.makedirs(run_dir, exist_ok=True)
    run = _Run(cfg, run_dir)
    start = 0
    if state is not None:
        run.load_state(state)
        start = int(state["iteration"])
    lg = cfg.logger
    logger = RunLogger(run_dir, tensorboard=lg.tensorboard, csv_file=lg.csv, history=[tuple(h) for h in state["history"]] if state else None)
    try:
        logger.log_hparams(_flat_hparams(cfg))  # once per (re)written set of event files
        if state is None:
            with open(os.path.join(run_dir, "config.yaml"), "w") as f:
                f.write(to_yaml(cfg))
            logger.log(run.record_eval(0), step=0)
            save_checkpoint(run_dir, run.state(logger.history), iteration=0)
        bar = None
        if lg.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.iterations, initial=start, desc=f"{cfg.algo.name} on {cfg.env.name}", unit="it", dynamic_ncols=True)
        for it in range(start, cfg.iterations):
            batch = run.collect(it)
            out = run.update(batch.records)
            scalars = run.diagnostics(batch, out, it)
            step = it + 1
            if step % cfg.eval_every == 0 or step == cfg.iterations:
                scalars.update(run.record_eval(step))
            logger.log(scalars, step=step)
            if step % cfg.checkpoint_every == 0 or step == cfg.iterations:
                logger.flush()
                save_checkpoint(run_dir, run.state(logger.history), iteration=step)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(eval=f"{run.eval_expected[-1].mean().item():.3f}", mean_policy=f"{run.eval_mean[-1].mean().item():.3f}")
        if bar is not None:
            bar.close()
    finally:
        logger.close()
        run.close()
    if lg.plot:
        _plot(run, os.path.join(run_dir, "learning_curve.png"))
    return run.result()


register_configs()


def quiet_libraries() -> None:
    """Keep third-party INFO lines off the console of the Hydra apps.

    torchrl logs every growth of a LazyTensorStorage at INFO (it breaks the progress bar) and reads
    its level from RL_LOGGING_LEVEL when first imported (an explicit setting wins); Hydra sends
    INFO of every library to the console, where PyOpenGL (loaded by mujoco) announces a missing
    optional accelerator module.
    """
    import logging

    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    logging.getLogger("OpenGL").setLevel(logging.WARNING)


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
_REFUSED = (ConfigError, FileNotFoundError, CheckpointError)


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
            check_config(job)
        except _REFUSED as err:
            _refuse(err)
        if job.resume:
            # Hydra's run_job reads these after the callbacks, from this same config object
            with read_write(config.hydra), open_dict(config.hydra):
                config.hydra.run.dir = str(job.resume)
                config.hydra.output_subdir = None

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        from hydra.core.global_hydra import GlobalHydra

        loader = GlobalHydra.instance().config_loader()
        for job in _sweep_jobs(config) or []:
            try:
                check_config(_job_config(loader.load_sweep_config(config, job)))
            except _REFUSED as err:
                _refuse(err, job)


def main() -> None:
    """Console script ``pgpe-train``: the Hydra app over the packaged ``configs/``. Every job's
    config is checked (:class:`ValidateFirst`, :func:`check_config`) before Hydra creates its
    directory."""
    import hydra

    quiet_libraries()

    @hydra.main(config_path="pkg://pgpe_rl.configs", config_name="config", version_base="1.3")
    def _app(cfg: DictConfig) -> None:
        from hydra.core.hydra_config import HydraConfig

        run_dir = cfg.out_dir or HydraConfig.get().runtime.output_dir
        res = train(cfg, run_dir=None if cfg.resume else run_dir)
        # a resumed run has its own config, not the command line's defaults
        run_cfg = _saved_config(res.run_dir) if cfg.resume else cfg
        first, last = res.expected_return[0].mean().item(), res.expected_return[-1].mean().item()
        print(f"{run_cfg.algo.name} on {run_cfg.env.name}: eval expected return {first:.3f} -> {last:.3f} "
              f"({res.expected_return.shape[-1]} trials); run directory {res.run_dir}")

    _app()


def _saved_config(run_dir: str) -> DictConfig:
    """The config a run was started with, as :func:`train` saved it in ``run_dir``."""
    with open(os.path.join(run_dir, "config.yaml")) as f:
        return from_yaml(f.read())


if __name__ == "__main__":
    main()
