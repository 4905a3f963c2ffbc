"""Structured-config schemas of the training system and their validation.

Layout: ``algo`` holds the estimator's options and three sections by concern, ``algo.optim``
(:class:`OptimConfig`: the step), ``algo.explore`` (:class:`ExploreConfig`: τ's start, floor and
growth) and ``algo.restart`` (:class:`RestartConfig`); then ``env``, ``policy``, ``logger``,
``collector``, ``store`` and the run's counts.

OmegaConf checks key names, types and choices against these dataclasses (an unknown or misspelt
key, a wrong type or a choice a StrEnum does not list fails with the full key, e.g. ``algo.lrr``,
``algo.baseline``) while Hydra composes; :func:`validate` checks ranges and combinations (every
float of the schema finite, τ₀ not below its floor, the optional packages a choice needs) and
raises :class:`ConfigError` naming the full key and the value. Both happen before any env,
logger or file is created: ``pgpe-train`` runs :func:`validate` on every job's config before
Hydra makes a run directory (``pgpe_rl.train.ValidateFirst``).
"""

from __future__ import annotations

import dataclasses
import enum
import importlib.util
import math
import typing
from dataclasses import dataclass, field
from typing import Any, Optional

from omegaconf import DictConfig, OmegaConf

__all__ = [
    "AlgoConfig",
    "OptimConfig",
    "ExploreConfig",
    "explore_start",
    "RestartConfig",
    "EnvConfig",
    "PolicyConfig",
    "LoggerConfig",
    "CollectorConfig",
    "StoreConfig",
    "TrainConfig",
    "Family",
    "Baseline",
    "Weighting",
    "OptimizerKind",
    "Shaping",
    "UpdateRule",
    "RewardTransform",
    "EnvName",
    "Features",
    "ReachModel",
    "DType",
    "PolicyKind",
    "Backend",
    "ConfigError",
    "register_configs",
    "validate",
    "to_yaml",
    "from_yaml",
    "migrate_layout",
]


# ---------------------------------------------------------------------------- choices
# Every string choice of the schema is a StrEnum whose member names are its values: OmegaConf
# converts a string to a member by name, so ``algo.baseline=mean`` fails while Hydra composes,
# naming ``algo.baseline`` and the allowed values. A member is a ``str`` equal to its value
# (``Baseline.optimal == "optimal"``, ``str(...)``, ``f"{...}"`` and hashing as the plain string),
# so library code receiving one treats it as that string.
class Family(enum.StrEnum):
    pgpe = "pgpe"
    reinforce = "reinforce"


class Baseline(enum.StrEnum):
    none = "none"
    moving = "moving"
    optimal = "optimal"
    optimal_per_coordinate = "optimal_per_coordinate"


class Weighting(enum.StrEnum):
    none = "none"
    naive = "naive"
    importance = "importance"


class Proposal(enum.StrEnum):
    sampler = "sampler"  # each record against its own ρ′ (§4.2.1)
    mixture = "mixture"  # against the window's mixture of samplers (the balance heuristic; beyond the thesis)


class ReuseWindow(enum.StrEnum):
    fixed = "fixed"  # the last algo.window iterations (all where null), the thesis
    max_ess = "max_ess"  # of those, per trial the newest K with the largest ESS (beyond the thesis)


class OptimizerKind(enum.StrEnum):
    normalized = "normalized"
    sgd = "sgd"
    adam = "adam"
    clipup = "clipup"
    trust_region = "trust_region"


class Shaping(enum.StrEnum):
    none = "none"
    centered_rank = "centered_rank"


class UpdateRule(enum.StrEnum):
    gradient = "gradient"
    natural = "natural"
    em = "em"


class RewardTransform(enum.StrEnum):
    shift = "shift"
    exp = "exp"
    none = "none"


class EnvName(enum.StrEnum):
    toy = "toy"
    cartpole = "cartpole"
    mountain_car = "mountain_car"
    reach_2dof = "reach_2dof"
    reach_4dof = "reach_4dof"
    reach_9dof = "reach_9dof"
    gym = "gym"
    torchrl = "torchrl"  # your own TorchRL env: env.make=module:function (pgpe_rl.envs.factory)


# The tasks whose episodes may end early, collected by TorchRL's collectors (pgpe_rl.trainers.episode_task)
EPISODE_TASKS = ("gym", "torchrl")


class Features(enum.StrEnum):
    auto = "auto"
    identity = "identity"
    identity_bias = "identity_bias"  # φ(s) = [s, 1]: a linear policy with a bias term
    cartpole_kernels = "cartpole_kernels"
    mountain_car_kernels = "mountain_car_kernels"


class ReachModel(enum.StrEnum):
    balanced = "balanced"  # state in fractions of the joint ranges, k₂ by §4.3.3's rule (docs/reaching.md)
    original = "original"  # state in radians, k₂ = 0.0005: the model of the first reproduction


class DType(enum.StrEnum):
    float32 = "float32"
    float64 = "float64"


class PolicyKind(enum.StrEnum):
    linear = "linear"
    mlp = "mlp"


class Backend(enum.StrEnum):
    local = "local"
    ray = "ray"


class ConfigError(ValueError):
    """A configuration value out of range, naming the full key and the value."""


# ---------------------------------------------------------------------------- schema
@dataclass
class OptimConfig:
    """``algo.optim``: how ρ is stepped from the estimate (the REINFORCE family: (M, σ))."""

    # normalized (ε = lr/‖∇ρĴ‖, the thesis) | sgd | adam | clipup | trust_region (the same step,
    # measured in the Fisher metric of p(θ|ρ): KL ≈ lr²/2 per step; PGPE only, natural=false)
    kind: OptimizerKind = OptimizerKind.normalized
    lr: Optional[float] = None  # None: the task's env.default_lr (the thesis' c per task)
    # Beyond the thesis (off by default), from modern ES practice:
    momentum: float = 0.9  # ClipUp's momentum
    max_speed: Optional[float] = None  # ClipUp's speed cap; None: 2·lr (evotorch's default)
    tau_lr: Optional[float] = None  # τ stepped on its own: τ ← τ + tau_lr·ĝ_τ; None: with η
    tau_max_change: Optional[float] = None  # bound on |Δτ/τ| per iteration (evotorch: 0.2)
    lr_decay: float = 1.0  # step size × lr_decay after every iteration
    # Beyond the thesis, what importance weighting allows (off by default): K steps per iteration
    # on the same window, each re-weighted at the current ρ; a trial stops when its ESS < min_ess·n.
    updates_per_iteration: int = 1
    min_ess: Optional[float] = None
    # trust_region only, beyond the thesis: β of an exponential average of the recent steps' unit
    # directions, stepped along at the same Fisher length lr (pgpe_rl.estimators.averaged_fisher_step;
    # 0: off; measured, not on by default: docs/gym.md).
    direction_average: float = 0.0
    # trust_region only, beyond the thesis: η and τ each take a Fisher step of length lr (KL ≈ lr²/2
    # each) instead of sharing one (τ's noise took about half of it: docs/gym.md); measured, off
    # (on HalfCheetah a shared step of length √2·lr gained as much: the length, not the split).
    separate_tau_step: bool = False


@dataclass
class ExploreConfig:
    """``algo.explore``: the search distribution's start and its bounds."""

    tau0: Optional[float] = None  # initial τ (or σ for REINFORCE); null: the task's env.default_tau0
    tau_floor: float = 0.05
    # η₀ ~ N(0, eta0_std²) per coordinate; null: the task's env.default_eta0_std
    eta0_std: Optional[float] = None
    # Beyond the thesis (off by default): where every return used is equal (a plateau, zero
    # gradient), τ ← min(growth·τ, tau_max) after the update.
    growth: Optional[float] = None
    tau_max: float = 8.0


@dataclass
class RestartConfig:
    """``algo.restart``, beyond the thesis (off by default): a trial whose best sampled return has
    not risen for ``patience`` iterations gets τ ← max(τ, algo.explore.tau0) again (a restart
    around its η)."""

    patience: Optional[int] = None
    # a restart also re-draws η ~ N(0, eta0_std²): a fresh search, whose stagnation is measured
    # against its own best return, not the run's (the optimizer's state is kept)
    fresh_eta: bool = False
    # keep the best ended search (η, τ and the mean return of the iteration it ended at) and end
    # the run on it where it beats the last search (a tie stays; IPOP-CMA-ES returns its best too)
    keep_best: bool = False
    # an iteration that samples the search's best return again (above the lowest it has sampled)
    # counts as a rise: a search on a return cap (InvertedPendulum's 1000) is not restarted off it.
    # null: the task's env.default_ties_are_progress, off on the thesis' tasks (on mountain car's
    # quantised returns it also holds searches on a tie below the goal) and on for env=gym and
    # env=torchrl (docs/gym.md has both measurements)
    ties_are_progress: Optional[bool] = None
    # no restart where fewer than `patience` iterations are left: a search started then cannot be
    # judged by the rule that started it, and with keep_best the run would end on the older one
    skip_late: bool = False


@dataclass
class AlgoConfig:
    """The method: a row of ../shared/EXPERIMENTS.md. The estimator's options are here, the update's in
    ``optim``, the search distribution's in ``explore``, the restarts in ``restart``."""

    name: str = "iw_pgpe_ob"  # a label for logs and plots
    family: Family = Family.pgpe
    baseline: Baseline = Baseline.optimal
    symmetric: bool = False  # symmetric sampling (§3.4.1), PGPE only
    weighting: Weighting = Weighting.importance
    truncation: Optional[float] = None  # w ← min{w, c}
    # the density a record's weight divides by: sampler (its own ρ′, the thesis) | mixture (the
    # window's samplers, multiple importance sampling's balance heuristic; PGPE family only)
    proposal: Proposal = Proposal.sampler
    self_normalize: bool = False
    leave_one_out: bool = False
    # ξ of the moving-average baseline: the thesis gives no value; 0.1 is the value of
    # Sehnke et al.'s PGPE implementation.
    xi: float = 0.1
    window: Optional[int] = None  # iterations of records reused (K); None keeps all
    # fixed: every record of the window | max_ess: per trial and step, the newest K ≤ window
    # iterations whose weights have the largest ESS (pgpe_rl.estimators.max_ess_window; IW-PGPE
    # with the sampler proposal, baseline optimal or none; beyond the thesis, docs/winning.md)
    reuse_window: ReuseWindow = ReuseWindow.fixed
    shaping: Shaping = Shaping.none  # fitness shaping of the returns (beyond the thesis)
    natural: bool = False  # natural gradient of p(θ|ρ): (τ², τ²/2) per coordinate
    # How the REINFORCE family updates (M, σ): gradient (the loss module + optimizer: REINFORCE,
    # -OB, IW-REINFORCE-OB) | natural (eNAC / TIW-eNAC, §2.3.2: the loss's gradient is the
    # natural gradient, stepped by the optimizer) | em (RWR / R³, §2.3.4: a closed-form EM
    # replacement of (M, σ); algo.optim is not used).
    update_rule: UpdateRule = UpdateRule.gradient
    # λ of the relative ridge λ·tr(A)/dim·I on the eNAC and RWR regressions (the thesis has none;
    # it only guards singular systems, e.g. N = 10 < 14 unknowns in eNAC's first iteration).
    ridge: float = 1e-6
    # RWR / R³ only. The EM bound needs weights ≥ 0 and mountain car's returns are < 0 (§2.3.4
    # weights by R): shift (R − min R, the default) | exp (exp(β(R − max R)/(max R − min R))) |
    # none (R itself, refused if negative); reward_beta is that β.
    reward_transform: RewardTransform = RewardTransform.shift
    reward_beta: float = 10.0
    # R³: ν of the flattened importance weights wᵛ (Hachiya et al. 2011 choose ν by
    # importance-weighted cross-validation; fixed here, 1 = plain weights).
    iw_flatten: float = 1.0
    # RWR / R³: σ² = Σ u Σₜ resid² / (T Σ u), the EM maximiser; false: the printed formula of
    # §2.3.4, which lacks the 1/T (an erratum).
    sigma_per_step: bool = True
    optim: OptimConfig = field(default_factory=OptimConfig)
    explore: ExploreConfig = field(default_factory=ExploreConfig)
    restart: RestartConfig = field(default_factory=RestartConfig)


@dataclass
class EnvConfig:
    """The task."""

    name: EnvName = EnvName.mountain_car
    horizon: int = 40  # T
    gamma: float = 0.95
    features: Features = Features.auto  # auto: the thesis' features for the task
    dtype: DType = DType.float32
    # The thesis' step constant c of ε = c/‖∇ρĴ‖ for this task: 1 for mountain car, 0.1 for the
    # toy and the humanoid (§4.3). It states none for cart-pole (§3.4.2); 0.1 is our choice.
    default_lr: float = 1.0
    # The search's start where algo.explore leaves it null, as default_lr: the thesis' η₀ ~ N(0, I)
    # and τ₀ = 1 (§4.3) for its tasks; env=gym sets a smaller one (configs/env/gym.yaml, docs/gym.md).
    default_tau0: float = 1.0
    default_eta0_std: float = 1.0
    # c of the start τ₀ = c·h_j/√ℓ for the linear policy's coordinates feeding action j (h_j its
    # half-range, ℓ the features), at least algo.explore.tau_floor, where algo.explore.tau0 is null:
    # every action's perturbation then spreads over c of its half-range, whatever ℓ and the action's
    # units. null: default_tau0 everywhere (the thesis' tasks). env=gym / torchrl set 0.5; an
    # unbounded action's coordinates and a non-linear policy keep default_tau0 (docs/gym.md).
    tau0_action_fraction: Optional[float] = None
    # algo.restart.ties_are_progress where it is null (and restarts are on): off on the thesis'
    # tasks, on for env=gym / torchrl, whose returns are often capped (configs/env/gym.yaml)
    default_ties_are_progress: bool = False
    force_bound: Optional[float] = None  # mountain car: None = the documented default (0.3)
    # the reach tasks' model (pgpe_rl.envs.humanoid): balanced (the default; §4.3.3's rule) or
    # original (the first reproduction's, under which the cost swamps the distance: docs/reaching.md)
    reach_model: ReachModel = ReachModel.balanced
    # env.name=gym: any Gymnasium task with a continuous (Box) action space; its episodes may end
    # early (docs/gym.md). features=auto is identity_bias there, a = Θᵀ[s; 1].
    id: Optional[str] = None  # the Gymnasium id, e.g. InvertedPendulum-v5 (was gym_id)
    max_episode_steps: Optional[int] = None  # gymnasium.make's time limit; null: the registered one
    # env.name=torchrl: your own TorchRL env, 'module:function' with function(num_envs[, first_index=i])
    # returning an EnvBase of batch [num_envs] (pgpe_rl.envs.factory); otherwise as env=gym
    make: Optional[str] = None
    # env=gym: further keywords of gymnasium.make (+env.kwargs.terminate_when_unhealthy=false);
    # env=torchrl: of env.make's factory
    kwargs: dict[str, Any] = field(default_factory=dict)
    clip_actions: bool = True  # clip a to the action space's bounds before the env sees it
    normalize_obs: bool = False  # a running observation normaliser before φ, per trial
    # with normalize_obs: empty the store when a trial's map moved more than this after a
    # refresh (max over coordinates of |Δloc|/scale + |Δ log scale|): the older records' θ
    # meant another policy (docs/gym.md measured what reuse across a moving map costs)
    normalizer_clear_shift: float = 0.5


@dataclass
class PolicyConfig:
    """The deterministic policy whose parameters θ PGPE searches."""

    kind: PolicyKind = PolicyKind.linear  # linear a = Θᵀφ(s) | mlp (PGPE over its flattened weights)
    hidden: list[int] = field(default_factory=lambda: [16])
    action_scale: float = 1.0  # MLP output tanh(·) × action_scale


@dataclass
class LoggerConfig:
    """Where a run's monitoring goes (``pgpe_rl.monitoring``)."""

    tensorboard: bool = True
    csv: bool = True
    progress: bool = True
    plot: bool = True
    # K: on a reach task or env=gym with TensorBoard, every K-th iteration (and the last) logs one
    # episode of trial 0's mean policy as an animation, video/mean_policy (pgpe_rl.trainers.video);
    # ignored on the other tasks; null = off. configs/logger/default.yaml (the CLI's) sets 25.
    video_every: Optional[int] = None


@dataclass
class CollectorConfig:
    """Where the episodes are collected (``pgpe_rl.collectors.parallel``, ``docs/scaling_out.md``).

    The bits of a run depend on ``shards`` (the units of randomness), never on ``workers`` or
    ``backend``; without random draws inside the rollout (mountain car, the reach tasks) not on
    ``shards`` either.
    """

    workers: int = 1  # K: worker processes (backend=local) or Ray actors (backend=ray); 1 = here
    backend: Backend = Backend.local  # local (TorchRL ParallelEnv on this machine) | ray (pgpe_rl[ray])
    # S: each iteration's episodes in S contiguous shards, each with its own env/action seeds;
    # null = workers. Fix it to compare runs with different numbers of workers on a task whose
    # rollouts draw random numbers (toy, cart-pole, the REINFORCE family).
    shards: Optional[int] = None
    retries: int = 1  # a collection whose worker died is rerun this often, then the run fails
    ray_address: Optional[str] = None  # backend=ray: null = a local instance; "auto" = the cluster
    ray_cpus_per_worker: float = 1.0


@dataclass
class StoreConfig:
    """The replay store of the records (``pgpe_rl.data.EpisodeStore``)."""

    # false: PGPE records without their trajectory (no loss reads it; 10⁵ records at d = 162,
    # T = 100 take 0.39 GB instead of 1.51 GB, benchmarks/store_memory.py)
    keep_trajectories: bool = True
    # a directory: the records in memory-mapped files there (stores larger than memory)
    memmap_dir: Optional[str] = None


@dataclass
class TrainConfig:
    """Everything a run needs; ``pgpe-train`` / ``recipes/train.py`` take it from Hydra."""

    algo: AlgoConfig = field(default_factory=AlgoConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    store: StoreConfig = field(default_factory=StoreConfig)
    seed: int = 0
    iterations: int = 100
    episodes: int = 10  # N per iteration and trial
    trials: int = 1  # independent runs batched as tensors
    eval_episodes: int = 100
    eval_every: int = 1
    checkpoint_every: int = 1
    resume: Optional[str] = None  # a run directory to continue
    out_dir: Optional[str] = None  # None: Hydra's output directory


def register_configs() -> None:
    """Register the schema with Hydra's ConfigStore as ``train_schema``."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConfig)


def env_kwargs(cfg_env: DictConfig) -> dict[str, Any]:
    """``env.kwargs`` as a plain dict (what ``gymnasium.make`` or ``env.make``'s factory receives;
    picklable, for worker processes)."""
    kwargs = cfg_env.get("kwargs") or {}
    return dict(OmegaConf.to_container(kwargs, resolve=True)) if isinstance(kwargs, DictConfig) else dict(kwargs)


def _fail(key: str, value: Any, why: str) -> None:
    if isinstance(value, enum.Enum):  # a choice reads as the string it was given as
        value = value.value
    raise ConfigError(f"{key}={value!r}: {why}")


def _check_schema(c: DictConfig) -> None:
    """Hydra's ``+key=value`` adds keys even to a structured config; re-merging the plain values
    into a fresh schema refuses anything the schema does not have (or a choice it does not list),
    naming the full key."""
    from omegaconf.errors import OmegaConfBaseException

    plain = OmegaConf.to_container(c, resolve=True)
    plain.pop("hydra", None)
    try:
        OmegaConf.merge(OmegaConf.structured(TrainConfig), plain)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None) or "?"
        raise ConfigError(f"{key}: {str(err).splitlines()[0]} (not in the schema pgpe_rl.config.TrainConfig)") from None


def _float_keys(schema: type = TrainConfig, prefix: str = "") -> list[tuple[str, bool]]:
    """Every float field of the schema as (full key, whether null is allowed), nested ones included."""
    out = []
    hints = typing.get_type_hints(schema)
    for f in dataclasses.fields(schema):
        hint = hints[f.name]
        args = typing.get_args(hint)
        if dataclasses.is_dataclass(hint):
            out += _float_keys(hint, f"{prefix}{f.name}.")
        elif hint is float or (typing.get_origin(hint) is typing.Union and float in args):
            out.append((f"{prefix}{f.name}", type(None) in args))
    return out


def _check_finite(c: DictConfig) -> None:
    """inf and nan pass most range checks (inf > 0) and mean nothing for any float of the schema:
    a run would fail later (η₀ = inf·z, τ = inf) without naming the key. null is the way to
    switch an optional value off."""
    for key, nullable in _float_keys():
        value = OmegaConf.select(c, key)
        if value is not None and not math.isfinite(value):
            _fail(key, value, "must be a finite number" + (" (or null)" if nullable else ""))


def _need_package(key: str, value: Any, module: str, what: str, extra: str) -> None:
    if importlib.util.find_spec(module) is None:
        _fail(key, value, f"needs {what}, the optional extra: pip install 'pgpe_rl[{extra}]'")


def validate(cfg: DictConfig | TrainConfig) -> None:
    """Range and combination checks; raises :class:`ConfigError` naming the full key.

    Key names, types and the string choices (the StrEnums above) are the schema's: OmegaConf
    refuses a wrong one while Hydra composes, and :func:`_check_schema` here for a config built
    another way."""
    c = cfg if isinstance(cfg, DictConfig) else OmegaConf.structured(cfg)
    _check_schema(c)
    _check_finite(c)
    _validate_algo(c)
    _validate_run(c)
    _validate_collector(c)
    _validate_logger(c)


def ties_are_progress(cfg: DictConfig | TrainConfig) -> bool:
    """``algo.restart.ties_are_progress`` of a run: its value, or the task's
    ``env.default_ties_are_progress`` where it is null; False without restarts."""
    r = cfg.algo.restart
    if r.patience is None:
        return False
    return bool(r.ties_are_progress if r.ties_are_progress is not None else cfg.env.default_ties_are_progress)


def explore_start(cfg: DictConfig | TrainConfig) -> tuple[float, float]:
    """(τ₀, η₀'s standard deviation) of a run: ``algo.explore.tau0`` / ``eta0_std``, or the task's
    ``env.default_tau0`` / ``default_eta0_std`` where they are null (as ``algo.optim.lr`` and
    ``env.default_lr``)."""
    x, e = cfg.algo.explore, cfg.env
    return (float(x.tau0 if x.tau0 is not None else e.default_tau0),
            float(x.eta0_std if x.eta0_std is not None else e.default_eta0_std))


def _validate_logger(c: DictConfig) -> None:
    k = c.logger.video_every
    if k is not None and k < 1:
        _fail("logger.video_every", k, "must be a positive integer (every K-th iteration) or null (no videos)")


def _validate_algo(c: DictConfig) -> None:
    a, p = c.algo, c.policy
    o, x, r = a.optim, a.explore, a.restart
    # -- algo.optim
    if o.lr is not None and not o.lr > 0:
        _fail("algo.optim.lr", o.lr, "must be > 0 (or null for env.default_lr)")
    if not 0 <= o.momentum < 1:
        _fail("algo.optim.momentum", o.momentum, "must be in [0, 1)")
    for key in ("max_speed", "tau_lr", "tau_max_change"):
        if o[key] is not None and not o[key] > 0:
            _fail(f"algo.optim.{key}", o[key], "must be > 0 or null")
    if not 0 < o.lr_decay <= 1:
        _fail("algo.optim.lr_decay", o.lr_decay, "must be in (0, 1]")
    if o.updates_per_iteration < 1:
        _fail("algo.optim.updates_per_iteration", o.updates_per_iteration, "must be ≥ 1")
    if o.updates_per_iteration > 1 and a.weighting != "importance":
        _fail("algo.optim.updates_per_iteration", o.updates_per_iteration,
              f"steps beyond the first reuse the records at a new ρ: they need algo.weighting=importance, not {a.weighting}")
    if o.min_ess is not None and not 0 < o.min_ess <= 1:
        _fail("algo.optim.min_ess", o.min_ess, "must be in (0, 1] (a fraction of the records) or null")
    if o.kind == "trust_region" and a.natural:
        _fail("algo.natural", a.natural, "algo.optim.kind=trust_region applies the inverse Fisher itself; set algo.natural=false")
    if not 0 <= o.direction_average < 1:
        _fail("algo.optim.direction_average", o.direction_average, "must be in [0, 1)")
    if o.direction_average > 0 and o.kind != "trust_region":
        _fail("algo.optim.direction_average", o.direction_average,
              f"averages the trust region's step directions: it needs algo.optim.kind=trust_region, not {o.kind} "
              "(ClipUp has algo.optim.momentum)")
    if o.separate_tau_step and (o.kind != "trust_region" or o.tau_lr is not None or o.direction_average > 0):
        why = (f"is a form of algo.optim.kind=trust_region, not {o.kind}" if o.kind != "trust_region" else
               "gives τ its own trust-region step: not with algo.optim.tau_lr (τ stepped by SGD)" if o.tau_lr is not None else
               "is not combined with algo.optim.direction_average")
        _fail("algo.optim.separate_tau_step", o.separate_tau_step, why)
    # -- algo.explore (τ₀ and η₀'s scale: the task's where null, and the error names where each came from)
    tau0, eta0_std = explore_start(c)
    tau0_key = "algo.explore.tau0" if x.tau0 is not None else "env.default_tau0"
    eta0_key = "algo.explore.eta0_std" if x.eta0_std is not None else "env.default_eta0_std"
    if not tau0 > 0:
        _fail(tau0_key, tau0, "must be > 0 (a standard deviation)")
    if not x.tau_floor > 0:
        _fail("algo.explore.tau_floor", x.tau_floor, "must be > 0")
    if tau0 < x.tau_floor:
        # training clamps τ (σ) to the floor after every update, so a τ₀ below it is a start the
        # run never returns to: the first iteration would sample below the floor
        _fail(tau0_key, tau0,
              f"below the floor algo.explore.tau_floor={x.tau_floor}: set {tau0_key} ≥ algo.explore.tau_floor")
    if not eta0_std >= 0:
        _fail(eta0_key, eta0_std, "must be ≥ 0")
    f = c.env.tau0_action_fraction
    if f is not None and not (math.isfinite(f) and f > 0):
        _fail("env.tau0_action_fraction", f, "must be > 0 (the perturbed action's spread, a fraction of its half-range) or null")
    if x.growth is not None and not x.growth > 1:
        _fail("algo.explore.growth", x.growth, "must be > 1 or null")
    if not x.tau_max > 0:
        _fail("algo.explore.tau_max", x.tau_max, "must be > 0")
    if x.growth is not None and x.tau_max < x.tau_floor:
        _fail("algo.explore.tau_max", x.tau_max, f"the cap of τ's growth is below the floor algo.explore.tau_floor={x.tau_floor}")
    # -- algo.restart
    if r.patience is not None and r.patience < 1:
        _fail("algo.restart.patience", r.patience, "must be ≥ 1 or null")
    needs_restarts = [k for k in ("fresh_eta", "keep_best", "ties_are_progress", "skip_late") if getattr(r, k)]
    if r.patience is None and needs_restarts:
        _fail(f"algo.restart.{needs_restarts[0]}", True, "applies to restarts: set algo.restart.patience too")
    # -- the estimator
    if not 0 < a.xi <= 1:
        _fail("algo.xi", a.xi, "must be in (0, 1]")
    if a.truncation is not None and not a.truncation > 0:
        _fail("algo.truncation", a.truncation, "must be > 0 or null")
    if a.window is not None and a.window < 1:
        _fail("algo.window", a.window, "must be ≥ 1 or null (keep all)")
    if a.baseline == "moving" and a.weighting != "none":
        _fail("algo.baseline", a.baseline, f"the moving average is on-policy; it needs algo.weighting=none, not {a.weighting}")
    if a.reuse_window != "fixed":
        needs = {"algo.family": (a.family, "pgpe"), "algo.weighting": (a.weighting, "importance"),
                 "algo.proposal": (a.proposal, "sampler"), "algo.symmetric": (a.symmetric, False),
                 "algo.self_normalize": (a.self_normalize, False), "algo.leave_one_out": (a.leave_one_out, False),
                 "algo.shaping": (a.shaping, "none")}
        bad = [f"{k}={v} (needs {want})" for k, (v, want) in needs.items() if v != want]
        if a.baseline not in ("optimal", "none"):
            bad.append(f"algo.baseline={a.baseline} (needs optimal or none)")
        if bad:
            _fail("algo.reuse_window", a.reuse_window, "the max-ESS window is an option of IW-PGPE: " + "; ".join(bad))
    if a.proposal != "sampler" and (a.weighting != "importance" or a.family != "pgpe"):
        _fail("algo.proposal", a.proposal, f"needs algo.weighting=importance and algo.family=pgpe; got {a.weighting}, {a.family}")
    if (a.truncation is not None or a.self_normalize) and a.weighting != "importance":
        _fail("algo.weighting", a.weighting, "algo.truncation / algo.self_normalize need algo.weighting=importance")
    if a.leave_one_out and a.baseline not in ("optimal", "optimal_per_coordinate"):
        _fail("algo.leave_one_out", a.leave_one_out, "applies to the optimal baselines only")
    if not a.ridge >= 0:
        _fail("algo.ridge", a.ridge, "must be ≥ 0")
    if not a.reward_beta > 0:
        _fail("algo.reward_beta", a.reward_beta, "must be > 0")
    if not 0 <= a.iw_flatten <= 1:
        _fail("algo.iw_flatten", a.iw_flatten, "must be in [0, 1]")
    if a.update_rule != "gradient":
        method = "eNAC" if a.update_rule == "natural" else "the EM update (RWR, R³)"
        if a.family != "reinforce":
            _fail("algo.update_rule", a.update_rule, f"{method} is a method of the Gaussian policy (algo.family=reinforce)")
        if a.baseline != "none":
            _fail("algo.baseline", a.baseline, f"{method} takes no baseline (eNAC fits its own constant); set algo.baseline=none")
        if a.self_normalize:
            _fail("algo.self_normalize", a.self_normalize, f"{method} is invariant to the scale of the weights; self-normalising does nothing")
        if a.update_rule == "em" and o.updates_per_iteration > 1:
            _fail("algo.optim.updates_per_iteration", o.updates_per_iteration, f"{method} replaces (M, σ) in closed form: one update per iteration")
    if a.family == "reinforce":
        if a.symmetric:
            _fail("algo.symmetric", a.symmetric, "symmetric sampling is a PGPE method (algo.family=pgpe)")
        if a.baseline == "optimal_per_coordinate":
            _fail("algo.baseline", a.baseline, "REINFORCE supports none | moving | optimal")
        if p.kind != "linear":
            _fail("policy.kind", p.kind, "REINFORCE uses the linear Gaussian policy")
        if o.kind == "trust_region":
            _fail("algo.optim.kind", o.kind, "the Fisher metric is that of p(θ|ρ): a PGPE option (algo.family=pgpe)")
        if o.tau_max_change is not None:
            _fail("algo.optim.tau_max_change", o.tau_max_change, "bounds τ of p(θ|ρ): a PGPE option (σ has its floor only)")
        if x.growth is not None:
            _fail("algo.explore.growth", x.growth, "τ growth on a plateau is an option of the PGPE family")
        if r.patience is not None:
            _fail("algo.restart.patience", r.patience, "restarts of τ are an option of the PGPE family")
        if a.shaping != "none" or a.natural:
            _fail("algo.shaping" if a.shaping != "none" else "algo.natural", a.shaping if a.shaping != "none" else a.natural,
                  "fitness shaping and the natural gradient are options of the PGPE family")


def _validate_run(c: DictConfig) -> None:
    a, e, p = c.algo, c.env, c.policy
    if not e.default_lr > 0:
        _fail("env.default_lr", e.default_lr, "must be > 0")
    if c.episodes < 1:
        _fail("episodes", c.episodes, "must be ≥ 1")
    if a.symmetric and c.episodes % 2:
        _fail("episodes", c.episodes, "symmetric sampling needs an even number of episodes (pairs)")
    if c.episodes == 1 and a.window == 1:  # one record per estimate: these give exactly zero, every iteration
        why = ("its optimal baseline is that episode's own return (b = R)" if a.baseline in ("optimal", "optimal_per_coordinate") and not a.leave_one_out
               else "the shift of its rewards by their minimum makes the one weight 0" if a.update_rule == "em" and a.reward_transform == "shift"
               else "the centred rank of one return is 0" if a.shaping != "none" else None)
        if why is not None:
            _fail("episodes", c.episodes, f"{a.name} estimates each step from this iteration's episodes only (algo.window=1), and "
                  f"with one of them {why}: it would never move (before session 44 it ran without a word). Use episodes ≥ 2, "
                  "or a method that reuses earlier iterations (algo.window > 1 or null)")
    if c.trials < 1:
        _fail("trials", c.trials, "must be ≥ 1")
    if c.iterations < 0:
        _fail("iterations", c.iterations, "must be ≥ 0")
    if c.eval_episodes < 1:
        _fail("eval_episodes", c.eval_episodes, "must be ≥ 1")
    for key in ("eval_every", "checkpoint_every"):
        if c[key] < 1:
            _fail(key, c[key], "must be ≥ 1")
    if e.horizon < 1:
        _fail("env.horizon", e.horizon, "must be ≥ 1")
    if not 0 < e.gamma <= 1:
        _fail("env.gamma", e.gamma, "must be in (0, 1]")
    # a kernel map is laid out on its own task's state (centres and widths of its variables)
    kernels_of = {"cartpole_kernels": "cartpole", "mountain_car_kernels": "mountain_car"}
    if e.name not in EPISODE_TASKS and e.features in kernels_of and e.name != kernels_of[e.features]:
        _fail("env.features", e.features, f"are the kernels of env={kernels_of[e.features]}'s state; env={e.name} takes "
              "auto (its own features), identity or identity_bias")
    if e.force_bound is not None and not e.force_bound > 0:
        _fail("env.force_bound", e.force_bound, "must be > 0")
    # the keys of one env group that another would ignore (env.id without env=gym trained mountain car)
    owners = {"id": ("gym", "is the Gymnasium id"), "make": ("torchrl", "is the TorchRL env factory, 'module:function'"),
              "max_episode_steps": ("gym", "is Gymnasium's time limit (elsewhere an episode ends at the env's done or at env.horizon)")}
    for key, (owner, what) in owners.items():
        if e[key] is not None and e.name != owner:
            _fail(f"env.{key}", e[key], f"{what}, read by env={owner} only; env={e.name} would ignore it")
    if e.normalize_obs and e.name not in EPISODE_TASKS:
        _fail("env.normalize_obs", e.normalize_obs, f"the observation normaliser is one of env=gym and env=torchrl; "
              f"env={e.name} would ignore it")
    if e.name in EPISODE_TASKS:
        name = f"env.name={e.name}"
        if e.name == "gym":
            _need_package("env.name", e.name, "gymnasium", "Gymnasium", "gym")
            if not e.id:
                _fail("env.id", e.id, "env.name=gym needs a Gymnasium id")
        else:
            if not e.make:
                _fail("env.make", e.make, "env.name=torchrl needs an env factory, 'module:function' "
                      "(function(num_envs) returns a TorchRL EnvBase of batch [num_envs])")
        col = c.collector
        if col.shards is not None and col.shards != col.workers:
            _fail("collector.shards", col.shards, f"{name}: its bits never depend on the workers, so there are no "
                  "shards to fix; leave it null")
        from pgpe_rl.trainers.episode_task import eval_round, remote_collection

        if remote_collection(c):

            slots = {"trials·episodes": c.trials * c.episodes, "trials·c (evaluation round)": c.trials * eval_round(2 * c.eval_episodes, c.episodes)}
            for what, num in slots.items():
                if num % col.workers:
                    _fail("collector.workers", col.workers, f"{name}: must divide {what} = {num} "
                          "(each worker runs an equal share of the slots)")
        if e.features not in ("auto", "identity", "identity_bias"):
            _fail("env.features", e.features, f"{name} takes auto | identity | identity_bias")
        if a.family == "reinforce" and a.update_rule == "em" and e.normalize_obs and e.features == "identity":
            _fail("env.features", e.features, "the EM update (RWR, R³) under env.normalize_obs re-expresses its fitted "
                  "policy in each new map, which needs the bias feature: use identity_bias (or auto)")
        if e.max_episode_steps is not None and e.max_episode_steps < 1:
            _fail("env.max_episode_steps", e.max_episode_steps, "must be ≥ 1 or null")
        if not e.normalizer_clear_shift > 0:
            _fail("env.normalizer_clear_shift", e.normalizer_clear_shift, "must be > 0")
        kwargs = env_kwargs(e)
        if e.name == "gym":
            from pgpe_rl.envs.gym import GymSpaceError, check_gym_id

            if kwargs.get("render_mode") not in (None, "rgb_array"):  # "human": a window per slot, or SIGABRT headless
                _fail("env.kwargs.render_mode", kwargs["render_mode"], "the run's slots do not render on screen; "
                      "logger.video_every logs the mean policy's episodes and pgpe-eval --gif writes one: drop it")

            steps = {} if e.max_episode_steps is None else {"max_episode_steps": e.max_episode_steps}
            try:  # an unknown id or a discrete action space, before anything is built
                check_gym_id(e.id, field="env.id", **steps, **kwargs)
            except (GymSpaceError, ModuleNotFoundError) as err:
                raise ConfigError(str(err)) from None
            except TypeError as err:  # a keyword gymnasium.make's env does not take
                _fail("env.kwargs", kwargs, f"gymnasium.make({e.id!r}, **env.kwargs) refused them: {err}")
        else:
            from pgpe_rl.envs.factory import EnvFactoryError, check_env_factory

            try:  # an unimportable factory, a wrong batch, a discrete action, before anything is written
                check_env_factory(e.make, field="env.make", workers=col.workers if remote_collection(c) else 1, **kwargs)
            except EnvFactoryError as err:
                raise ConfigError(str(err)) from None
    elif e.kwargs:
        _fail("env.kwargs", env_kwargs(e), f"env.name={e.name}: only env=gym and env=torchrl take keywords")
    if p.kind == "mlp" and (not p.hidden or any(h < 1 for h in p.hidden)):
        _fail("policy.hidden", list(p.hidden), "needs positive layer sizes")
    if not p.action_scale > 0:
        _fail("policy.action_scale", p.action_scale, "must be > 0")


def _validate_collector(c: DictConfig) -> None:
    col = c.collector
    if col.workers < 1:
        _fail("collector.workers", col.workers, "must be ≥ 1")
    if col.shards is not None and col.shards < col.workers:
        _fail("collector.shards", col.shards, f"must be ≥ collector.workers ({col.workers}) or null")
    shards = col.workers if col.shards is None else col.shards
    eval_batch = c.trials * c.eval_episodes
    if shards > c.trials * c.episodes or shards > eval_batch:
        key = "collector.shards" if col.shards is not None else "collector.workers"
        _fail(key, shards, f"more shards than episodes in a collection (trials·episodes = {c.trials * c.episodes}, "
              f"trials·eval_episodes = {eval_batch})")
    if col.retries < 0:
        _fail("collector.retries", col.retries, "must be ≥ 0")
    if not col.ray_cpus_per_worker > 0:
        _fail("collector.ray_cpus_per_worker", col.ray_cpus_per_worker, "must be > 0")
    if col.backend == "ray":
        _need_package("collector.backend", col.backend, "ray", "Ray", "ray")


def to_yaml(cfg: DictConfig | TrainConfig) -> str:
    """The resolved config as YAML text (what checkpoints store: ``weights_only`` loadable)."""
    c = cfg if isinstance(cfg, DictConfig) else OmegaConf.structured(cfg)
    return OmegaConf.to_yaml(c, resolve=True)


# The keys of ``algo`` before it was split by concern, and where each went: the config of a
# checkpoint or a run's config.yaml written before then is moved on reading (:func:`from_yaml`).
_MOVED = {
    "optimizer": ("optim", "kind"),
    "lr": ("optim", "lr"),
    "momentum": ("optim", "momentum"),
    "max_speed": ("optim", "max_speed"),
    "tau_lr": ("optim", "tau_lr"),
    "tau_max_change": ("optim", "tau_max_change"),
    "lr_decay": ("optim", "lr_decay"),
    "updates_per_iteration": ("optim", "updates_per_iteration"),
    "min_ess": ("optim", "min_ess"),
    "tau0": ("explore", "tau0"),
    "tau_floor": ("explore", "tau_floor"),
    "eta0_std": ("explore", "eta0_std"),
    "explore_growth": ("explore", "growth"),
    "explore_tau_max": ("explore", "tau_max"),
    "restart_patience": ("restart", "patience"),
    "restart_eta": ("restart", "fresh_eta"),
    "restart_keep_best": ("restart", "keep_best"),
}


def migrate_layout(plain: dict) -> dict:
    """A config as plain containers with the keys of the earlier flat ``algo`` layout moved to
    their sections (``algo.restart_patience`` → ``algo.restart.patience``, see ``_MOVED``); a
    config of the current layout is returned as it is. Sections added since (``store``) take
    their defaults when merged into the schema; ``env.gym_id`` became ``env.id``."""
    algo = plain.get("algo")
    if isinstance(algo, dict):
        for old, (section, new) in _MOVED.items():
            if old in algo:
                algo.setdefault(section, {})[new] = algo.pop(old)
    env = plain.get("env")
    if isinstance(env, dict) and "gym_id" in env:  # renamed env.id with the Gymnasium path
        env["id"] = env.pop("gym_id")
    return plain


def from_yaml(text: str) -> DictConfig:
    """Parse YAML text into a config typed by :class:`TrainConfig` (unknown keys and choices fail);
    a config of the earlier flat ``algo`` layout is migrated (:func:`migrate_layout`)."""
    plain = migrate_layout(OmegaConf.to_container(OmegaConf.create(text)))
    return OmegaConf.merge(OmegaConf.structured(TrainConfig), plain)
