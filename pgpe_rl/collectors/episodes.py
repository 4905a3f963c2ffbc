"""θ-per-episode collection of fixed-length episodes (§2.3.3, §3.4, §4.3).

One call collects the N episodes of each of the trials ``*B`` as **one** batched rollout of an env
whose batch is the prod(B)·N episodes (flat index b·N + n), and returns

* ``trajectories``: a TensorDict ``[*B, N, T]`` in TorchRL's rollout layout (``"observation"``,
  ``"action"``, ``("next", "observation")``, ``("next", "reward")``, ...);
* ``returns``: the discounted returns R(h) = Σₜ γ^(t−1) rₜ, ``[*B, N]``;
* ``records``: one record per episode in the schema of ``docs/DESIGN.md`` (``theta`` and its
  ``trajectory``, or ``features``/``action``; ``return``, ``sample_log_prob``, the sampler,
  ``iteration``), ``[*B, N]``, ready for :class:`pgpe_rl.data.EpisodeStore`.

Engine, and why (measured by ``benchmarks/collect.py`` on this 2-core machine):

* ``"rollout"`` is TorchRL's ``env.rollout(T, policy, break_when_any_done=False)``. It works with
  any batched ``EnvBase`` with batch ``[prod(B)·N]`` (the MuJoCo env among them) and resets at
  the start of every call, so no episode can run with the previous call's θ (the
  ``reset_at_each_iter`` pitfall of ``Collector``). We chose it over ``Collector``, which adds
  about 30 % on top of ``env.rollout`` (``../shared/TORCHRL_NOTES.md``) and whose batches need
  ``reset_at_each_iter=True`` and ``frames_per_batch = N·T`` to mean "N fresh episodes of T
  steps". Its cost: a fixed ≈ 0.1 ms of TensorDict bookkeeping per batched step
  (``EnvBase.step``, ``_complete_done``, ``step_mdp``), several times the toy's or the mountain
  car's step at N = 1000, plus its final stack along the time dimension, a strided copy that
  costs ~4× the toy's physics at N = 10⁵ (the table in ``benchmarks/collect.py``): rollout/raw
  ≈ 0.2–0.3 on the toy.
* ``"fused"``, for the thesis' tasks (:class:`pgpe_rl.envs.BatchedTaskEnv`), runs the env's own
  transition code in a plain tensor loop (:meth:`~pgpe_rl.envs.BatchedTaskEnv.fused_rollout`) and
  returns the same TensorDict, bit for bit (``tests/collectors``). ``"auto"`` picks it whenever
  it applies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import EnvBase

from pgpe_rl.envs.base import BatchedTaskEnv
from pgpe_rl.estimators.reinforce import trajectory_statistics
from pgpe_rl.estimators.scores import hyper_log_prob
from pgpe_rl.policies import GaussianPolicy, LinearPolicy

__all__ = [
    "Engine",
    "EpisodeBatch",
    "NonFiniteRolloutError",
    "check_finite_rollout",
    "collect_gaussian",
    "collect_linear",
    "discounted_return",
    "gaussian_batch",
    "linear_batch",
    "rollout_fixed_horizon",
]

Engine = Literal["auto", "rollout", "fused"]


@dataclass(frozen=True)
class EpisodeBatch:
    """What one collection returns (shapes for trials ``*B``, N episodes, horizon T)."""

    trajectories: TensorDict
    """``[*B, N, T]``, TorchRL's rollout layout."""
    returns: torch.Tensor
    """``[*B, N]``, Σₜ γ^(t−1) rₜ."""
    records: TensorDict
    """``[*B, N]``, one record per episode (``docs/DESIGN.md``)."""


class NonFiniteRolloutError(ValueError):
    """A rollout produced NaN or ±inf (``../shared/RELIABILITY.md``).

    Attributes: ``iteration``, ``episode`` (index in ``[*B, N]``), ``step`` (0-based decision
    step), ``key``, ``value``, ``last_action`` (``None`` for a reset).
    """

    def __init__(
        self,
        message: str,
        *,
        iteration: int | None,
        episode: tuple[int, ...],
        step: int,
        key: object,
        value: float,
        last_action: list[float] | None,
    ) -> None:
        super().__init__(message)
        self.iteration = iteration
        self.episode = episode
        self.step = step
        self.key = key
        self.value = value
        self.last_action = last_action


def discounted_return(rewards: torch.Tensor, gamma: float) -> torch.Tensor:
    """R(h) = Σ_{t=1}^T γ^(t−1) rₜ over the last dimension (§2.1).

    Args:
        rewards: ``[..., T]``.
        gamma: discount factor in (0, 1].

    Returns:
        ``[...]`` in the dtype of ``rewards``.
    """
    _check_gamma(gamma)
    discounts = (gamma ** torch.arange(rewards.shape[-1], dtype=torch.float64)).to(rewards)
    return _sum_last(rewards * discounts)


def _sum_last(x: torch.Tensor) -> torch.Tensor:
    """Σ over the last dimension as a pairwise tree of elementwise additions.

    The bits of a reduction kernel depend on the memory layout, and the two engines lay
    trajectories out differently (``[N, T]`` or a view of ``[T, N]``); elementwise additions give
    the same bits for the same values in any layout. The time axis is moved to the front (a free
    view for the fused engine's time-major data) so that each addition reads contiguous rows.
    """
    x = x.movedim(-1, 0)
    while x.shape[0] > 1:
        half = x.shape[0] // 2
        folded = x[:half] + x[half : 2 * half]
        x = folded if x.shape[0] % 2 == 0 else torch.cat([folded, x[2 * half :]], dim=0)
    return x[0]


def _check_gamma(gamma: float) -> None:
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must lie in (0, 1]; got {gamma!r}")


def _check_horizon(horizon: int) -> None:
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be a positive int; got {horizon!r}")


def _env_episodes(env: EnvBase) -> int:
    if len(env.batch_size) != 1:
        raise ValueError(
            f"the env must have a 1-D batch [prod(B)·N] of episodes; got batch_size "
            f"{tuple(env.batch_size)}"
        )
    return int(env.batch_size[0])


def _action_dim(env: EnvBase, action_key: str = "action") -> int:
    """k, after checking that the action is continuous and in the observation's dtype."""
    spec = env.full_action_spec[action_key]
    if spec.dtype is None or not spec.dtype.is_floating_point:
        raise ValueError(f"the env's action spec must be continuous; got {spec}")
    obs_dtype = env.full_observation_spec["observation"].dtype
    if spec.dtype != obs_dtype:
        raise ValueError(
            f"the env's action dtype {spec.dtype} differs from its observation dtype {obs_dtype}:"
            " pgpe_rl's policies compute actions in the observation's dtype"
        )
    return int(spec.shape[-1])


def rollout_fixed_horizon(
    env: EnvBase,
    policy: TensorDictModuleBase,
    horizon: int,
    *,
    engine: Engine = "auto",
) -> TensorDictBase:
    """Run one fresh episode of ``horizon`` steps in each of the env's ``[E]`` batch entries.

    Args:
        env: a batched ``EnvBase`` with batch ``[E]``.
        policy: a TensorDict module writing the action; for ``engine="fused"`` it must also have a
            tensor-level ``act(observation) -> {key: tensor}`` (our policies have one).
        horizon: T.
        engine: ``"rollout"`` (``env.rollout``), ``"fused"`` (the env's tensor loop, thesis tasks
            only) or ``"auto"`` (fused where possible).

    Returns:
        TensorDict ``[E, T]``.

    Raises:
        ValueError: the env signalled ``done`` before the last step (episodes here have a fixed
            length; an env that terminates would be auto-reset in mid-episode).
    """
    _check_horizon(horizon)
    if engine not in ("auto", "rollout", "fused"):
        raise ValueError(f"engine must be 'auto', 'rollout' or 'fused'; got {engine!r}")
    fusable = isinstance(env, BatchedTaskEnv) and callable(getattr(policy, "act", None))
    if engine == "fused" and not fusable:
        raise ValueError(
            "engine='fused' needs a pgpe_rl.envs.BatchedTaskEnv (not wrapped in transforms) and a "
            f"policy with an act() method; got {type(env).__name__} and {type(policy).__name__}"
        )
    if engine == "fused" or (engine == "auto" and fusable):
        return env.fused_rollout(horizon, policy.act)
    data = env.rollout(
        horizon,
        policy,
        auto_reset=True,
        break_when_any_done=False,
        return_contiguous=True,
    )
    done = data.get(("next", "done"), None)
    if done is not None and horizon > 1 and bool(done[:, :-1].any()):
        episode, step = (int(i) for i in done[:, :-1].reshape(done.shape[0], -1).nonzero()[0])
        raise ValueError(
            f"episode {episode} signalled done at step {step} of {horizon}: pgpe_rl collects "
            "fixed-length episodes, so the env must not terminate before the horizon"
        )
    return data


def check_finite_rollout(
    data: TensorDictBase,
    *,
    iteration: int | None = None,
    batch_shape: tuple[int, ...] = (),
    action_key: str = "action",
) -> None:
    """Raise :class:`NonFiniteRolloutError` at the first NaN/±inf of a rollout ``[E, T]``.

    Checks every floating entry produced by the env (``("next", ...)``, and the reset observation
    at step 0) and by the policy (the other root entries). "First" is the earliest decision step;
    at equal steps a policy output comes before the env's answer to it. The message names the
    iteration, the episode (flat index and its place in ``[*B, N]``), the step, the entry, the
    value and the last action.
    """
    if data.batch_dims != 2:
        raise ValueError(f"expected a rollout of batch [E, T]; got {tuple(data.batch_size)}")
    num_envs, horizon = data.batch_size
    best: tuple[float, int, object] | None = None  # (time, flat index, key)
    bad_masks: dict[object, torch.Tensor] = {}
    for key, value in data.items(include_nested=True, leaves_only=True):
        if not isinstance(value, torch.Tensor) or not value.is_floating_point():
            continue
        # A sum is finite only if every term is (NaN and ±inf propagate): one cheap pass in the
        # common case (torch.isfinite costs ~25x a sum here); the exact scan only if it is not,
        # which also covers a finite sum that overflowed.
        if bool(torch.isfinite(value.sum())):
            continue
        is_next = isinstance(key, tuple) and key[0] == "next"
        bad = ~torch.isfinite(value.reshape(num_envs, horizon, -1)).all(-1)
        if key == "observation":
            # Later root observations are copies of ("next", "observation"): only the reset's.
            bad = bad.clone()
            bad[:, 1:] = False
        if not bool(bad.any()):
            continue
        bad_masks[key] = bad
        step_of = bad.any(0).nonzero()[0].item()
        env_idx = int(bad[:, step_of].nonzero()[0].item())
        # Time of the event: the reset before step 0, policy outputs at t, env answers at t + ½.
        time = step_of + (0.5 if is_next else 0.0) - (1.0 if key == "observation" else 0.0)
        if best is None or time < best[0]:
            best = (time, env_idx, key)
    if best is None:
        return
    _, env_idx, key = best
    step = int(bad_masks[key][env_idx].nonzero()[0].item())
    value = data.get(key)[env_idx, step].reshape(-1)
    first_bad = value[~torch.isfinite(value)][0].item()
    trials = math.prod(batch_shape)
    n = num_envs // trials if trials else num_envs
    place = tuple(int(i) for i in torch.unravel_index(torch.tensor(env_idx), (*batch_shape, n)))
    action = data.get(action_key, None)
    if key == "observation":
        last_action = None
        where = "at the reset before step 0"
    else:
        last_action = None if action is None else action[env_idx, step].reshape(-1).tolist()
        where = f"at step {step} of {horizon}"
    msg = (
        f"non-finite value {first_bad!r} in {key!r} of episode {env_idx} (index {list(place)} of "
        f"[*B, N] = {[*batch_shape, n]}) {where}"
        + ("" if iteration is None else f", iteration {iteration}")
        + f"; last action {last_action}"
    )
    if bad_masks.get(key) is not None:
        msg += f" ({int(bad_masks[key].any(-1).sum())} episode(s) affected in {key!r})"
    raise NonFiniteRolloutError(
        msg,
        iteration=iteration,
        episode=place,
        step=step,
        key=key,
        value=first_bad,
        last_action=last_action,
    )


def collect_linear(
    env: EnvBase,
    feature_map: nn.Module,
    theta: torch.Tensor,
    *,
    horizon: int,
    gamma: float,
    iteration: int = 0,
    eta: torch.Tensor | None = None,
    tau: torch.Tensor | None = None,
    engine: Engine = "auto",
    policy: TensorDictModuleBase | None = None,
) -> EpisodeBatch:
    """Collect one episode per θₙ with the linear deterministic policy (PGPE family, Eq. 2.3).

    Args:
        env: batched ``EnvBase``, batch ``[prod(B)·N]``, continuous action ``"action"`` ``[.., k]``.
        feature_map: φ applied to ``"observation"`` (``out_features`` = ℓ).
        theta: ``[*B, N, d]``, d = ℓ·k; episode (b, n) runs with θ[b, n].
        horizon: T. gamma: discount γ ∈ (0, 1]. iteration: written to the records and named in
            errors.
        eta, tau: ρ′ ``[*B, d]`` that drew θ; if given, the records carry ``sampler_eta``,
            ``sampler_tau`` and ``sample_log_prob`` = log p(θ|ρ′).
        engine: see :func:`rollout_fixed_horizon`.
        policy: another deterministic policy with one parameter vector per episode (e.g.
            :class:`pgpe_rl.policies.MLPPolicy`): anything with ``param_dim``,
            ``set_theta(theta [E, d])``, ``act`` and ``forward`` like :class:`LinearPolicy`.
            ``None``: ``LinearPolicy(feature_map)``.

    Returns:
        :class:`EpisodeBatch`; returns and records are in θ's dtype (the env runs in its own dtype,
        θ is cast to it for the policy; the records keep θ as given), except each record's
        ``trajectory`` (``observation`` ``[T, o]``, ``action`` ``[T, k]``, ``reward`` ``[T]``),
        which keeps the env's.
    """
    _check_horizon(horizon)
    _check_gamma(gamma)
    if theta.ndim < 2:
        raise ValueError(f"theta must have shape [*B, N, d]; got {tuple(theta.shape)}")
    if not bool(torch.isfinite(theta).all()):
        raise ValueError("theta contains NaN or inf")
    batch_shape, n, d = tuple(theta.shape[:-2]), theta.shape[-2], theta.shape[-1]
    k = _action_dim(env)
    ell = int(feature_map.out_features)
    if policy is None and d != ell * k:
        raise ValueError(
            f"theta's last dimension must be d = ℓ·k = {ell}·{k} = {ell * k}; got "
            f"{tuple(theta.shape)}"
        )
    if policy is not None and d != policy.param_dim:
        raise ValueError(f"theta's last dimension must be the policy's param_dim {policy.param_dim}; got {tuple(theta.shape)}")
    total = _env_episodes(env)
    if math.prod(batch_shape) * n != total:
        raise ValueError(
            f"theta of shape {tuple(theta.shape)} needs an env of {math.prod(batch_shape) * n} "
            f"episodes (prod(B)·N); the env has batch {tuple(env.batch_size)}"
        )
    if (eta is None) != (tau is None):
        raise ValueError("give both eta and tau (the sampler ρ′), or neither")
    if eta is not None and (eta.shape != (*batch_shape, d) or tau.shape != eta.shape):
        raise ValueError(
            f"eta and tau must have shape [*B, d] = {[*batch_shape, d]}; got "
            f"{tuple(eta.shape)} and {tuple(tau.shape)}"
        )

    obs_dtype = env.full_observation_spec["observation"].dtype
    if policy is None:
        policy = LinearPolicy(feature_map, action_dim=k)
    policy.set_theta(theta.reshape(total, d).to(obs_dtype))
    data = rollout_fixed_horizon(env, policy, horizon, engine=engine)
    return linear_batch(data, theta, gamma=gamma, iteration=iteration, eta=eta, tau=tau)


def linear_batch(
    data: TensorDictBase,
    theta: torch.Tensor,
    *,
    gamma: float,
    iteration: int = 0,
    eta: torch.Tensor | None = None,
    tau: torch.Tensor | None = None,
) -> EpisodeBatch:
    """The :class:`EpisodeBatch` of a rollout ``data`` ``[prod(B)·N, T]`` run with θ ``[*B, N, d]``.

    The second half of :func:`collect_linear`: the non-finite check, the discounted returns and
    the records. Parallel collection (:mod:`pgpe_rl.collectors.parallel`) gathers the rollouts of
    its workers into one ``data`` and finishes it here, so records are built the same way
    whatever collected them.
    """
    batch_shape, n = tuple(theta.shape[:-2]), theta.shape[-2]
    check_finite_rollout(data, iteration=iteration, batch_shape=batch_shape)

    trajectories = data.unflatten(0, (*batch_shape, n))
    raw_rewards = trajectories.get(("next", "reward")).squeeze(-1)
    returns = discounted_return(raw_rewards.to(theta.dtype), gamma)
    full = (*batch_shape, n)
    # The episode h = (s_t, a_t, r_t)_{t=1..T} that θ produced, in the env's dtype (views of the
    # rollout: the store copies them). PGPE's losses read only θ and the return; it is kept so
    # that a record is (θ, trajectory), and the store may drop it (keep_trajectories=False).
    trajectory = TensorDict(
        {
            "observation": trajectories.get("observation"),
            "action": trajectories.get("action"),
            "reward": raw_rewards,
        },
        batch_size=full,
    )
    records = pgpe_records(theta, returns, trajectory, iteration=iteration, eta=eta, tau=tau)
    return EpisodeBatch(trajectories=trajectories, returns=returns, records=records)


def pgpe_records(
    theta: torch.Tensor,
    returns: torch.Tensor,
    trajectory: TensorDictBase,
    *,
    iteration: int,
    eta: torch.Tensor | None,
    tau: torch.Tensor | None,
) -> TensorDict:
    """The PGPE records ``[*B, N]`` of one collection (``docs/DESIGN.md``): θ, the return, the
    iteration, the trajectory and, with the sampler ρ′ = (η, τ), ``sampler_eta``/``sampler_tau``
    and log p(θ|ρ′). Every collection path builds its records here."""
    full, d = tuple(theta.shape[:-1]), theta.shape[-1]
    records = TensorDict(
        {
            "theta": theta.detach(),
            "return": returns,
            "iteration": torch.full(full, iteration, dtype=torch.int64, device=theta.device),
            "trajectory": trajectory,
        },
        batch_size=full,
    )
    if eta is not None:
        # a copy of ρ′, not a view of the parameter: an optimizer steps η and τ in place, and the
        # records must keep the sampler that drew their θ (the REINFORCE records' (M, σ) likewise)
        records.set("sampler_eta", eta.detach().clone().unsqueeze(-2).expand(*full, d))
        records.set("sampler_tau", tau.detach().clone().unsqueeze(-2).expand(*full, d))
        records.set("sample_log_prob", hyper_log_prob(theta.detach(), eta.detach(), tau.detach()))
    return records


def collect_gaussian(
    env: EnvBase,
    feature_map: nn.Module,
    mu: torch.Tensor,
    sigma: torch.Tensor,
    *,
    horizon: int,
    gamma: float,
    iteration: int = 0,
    generator: torch.Generator | None = None,
    engine: Engine = "auto",
) -> EpisodeBatch:
    """Collect N episodes per trial with the Gaussian policy N(Mᵀφ(s), diag σ²) (REINFORCE family).

    The env's batch ``[prod(B)·N]`` fixes N. The records carry ``features`` ``[T, ℓ]``,
    ``action`` ``[T, k]`` (the sampled action, before any clipping by the env), ``return``,
    ``sample_log_prob`` = Σₜ log π(aₜ|sₜ; M, σ), ``sampler_mu``, ``sampler_sigma`` and
    ``iteration``.

    Args:
        env: batched ``EnvBase`` with a continuous action ``"action"`` ``[.., k]``.
        feature_map: φ (``out_features`` = ℓ).
        mu: ``[*B, ℓ, k]``. sigma: ``[*B, k]``.
        horizon, gamma, iteration, engine: as :func:`collect_linear`.
        generator: source of the action noise (``None``: torch's global RNG).
    """
    _check_horizon(horizon)
    _check_gamma(gamma)
    k = _action_dim(env)
    if mu.ndim < 2 or mu.shape[-1] != k:
        raise ValueError(
            f"mu must have shape [*B, ℓ, k] with k = {k} (the env's action dimension); got "
            f"{tuple(mu.shape)}"
        )
    batch_shape = tuple(mu.shape[:-2])
    total = _env_episodes(env)
    trials = math.prod(batch_shape)
    if total % trials:
        raise ValueError(
            f"the env's {total} episodes cannot be split into {trials} trials "
            f"(mu {tuple(mu.shape)})"
        )
    n = total // trials
    obs_dtype = env.full_observation_spec["observation"].dtype
    policy = GaussianPolicy(
        feature_map, mu.to(obs_dtype), sigma.to(obs_dtype), generator=generator
    )
    data = rollout_fixed_horizon(env, policy, horizon, engine=engine)
    return gaussian_batch(data, mu, sigma, gamma=gamma, iteration=iteration)


def gaussian_batch(
    data: TensorDictBase,
    mu: torch.Tensor,
    sigma: torch.Tensor,
    *,
    gamma: float,
    iteration: int = 0,
) -> EpisodeBatch:
    """The :class:`EpisodeBatch` of a rollout ``data`` ``[prod(B)·N, T]`` of the Gaussian policy
    (M ``[*B, ℓ, k]``, σ ``[*B, k]``): the second half of :func:`collect_gaussian`, shared with
    parallel collection like :func:`linear_batch`.

    Besides ``features`` and ``action`` (read by every loss of the family), each record holds the
    trajectory's statistics (:func:`~pgpe_rl.estimators.reinforce.trajectory_statistics`, in
    float64 whatever the dtypes: their form cancels, see :mod:`pgpe_rl.estimators.reinforce`):
    ``features_gram`` Σₜ φₜφₜᵀ ``[ℓ, ℓ]``, ``features_action`` Σₜ φₜaₜᵀ ``[ℓ, k]``, ``action_sq``
    Σₜ aₜ⊙aₜ ``[k]``. They do not depend on θ, so they are computed once here, when the
    trajectory is stored, and :class:`~pgpe_rl.objectives.GaussianReinforceLoss` reads them
    instead of the T steps every time it reuses the record."""
    batch_shape = tuple(mu.shape[:-2])
    k = int(mu.shape[-1])
    n = data.batch_size[0] // math.prod(batch_shape)
    check_finite_rollout(data, iteration=iteration, batch_shape=batch_shape)

    trajectories = data.unflatten(0, (*batch_shape, n))
    rewards = trajectories.get(("next", "reward")).squeeze(-1).to(mu.dtype)
    returns = discounted_return(rewards, gamma)
    full = (*batch_shape, n)
    features = trajectories.get("features").to(mu.dtype)
    action = trajectories.get("action").to(mu.dtype)
    stats = trajectory_statistics(action.to(torch.float64), features.to(torch.float64))
    records = TensorDict(
        {
            "features": features,
            "action": action,
            "features_gram": stats.gram,
            "features_action": stats.features_action,
            "action_sq": stats.action_sq,
            "return": returns,
            "sample_log_prob": _sum_last(trajectories.get("action_log_prob").to(mu.dtype)),
            "sampler_mu": mu.detach().clone().unsqueeze(-3).expand(*full, *mu.shape[-2:]),
            "sampler_sigma": sigma.detach().clone().unsqueeze(-2).expand(*full, k),
            "iteration": torch.full(full, iteration, dtype=torch.int64, device=mu.device),
        },
        batch_size=full,
    )
    return EpisodeBatch(trajectories=trajectories, returns=returns, records=records)
