"""The seven methods of Chapter 3 on the toy task (§3.4.1), shared by its recipes.

* :func:`fixed_rho_gradients` — many independent gradient estimates at one fixed (μ, σ) / (η, τ),
  for several discount factors at once (Table 3.1, Fig. 3.1);
* :func:`train_toy` — batched policy-update runs through the library's loss modules and the
  thesis' update ρ ← ρ + c ∇/‖∇‖ (:class:`~pgpe_rl.optim.NormalizedGradientAscent`), optionally
  with extra independent "probe" estimates at every iterate to measure the variance along the
  path (Fig. 3.2, 3.3, 3.4).

Runs, repetitions, probes and initial values are tensor dims; the only Python loops are over
iterations (sequential by definition) and, in the moving average, over the N samples of one batch.

REINFORCE runs the toy system without the env's state clamp (``ToyEnv(state_bound=None)``, the
printed equations, in float64): the clamp changes no reward, but REINFORCE's score reads the
state, which the clamp would change for an unstable μ (|1 + μ| > 1). float64 does not overflow
at these horizons (|s| ≲ 7¹⁹ for the μ the runs visit). PGPE keeps the clamp (returns only).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import torch

from pgpe_rl._seeding import derive_seed
from pgpe_rl.collectors import collect_gaussian, collect_linear, discounted_return
from pgpe_rl.distributions import GaussianHyperPolicy, LinearGaussianPolicyParams
from pgpe_rl.envs import IdentityFeatures, ToyEnv
from pgpe_rl.estimators import (
    moving_average_baseline,
    pgpe_gradient,
    pgpe_optimal_baseline,
    reinforce_gradient,
    reinforce_optimal_baseline,
    symmetric_optimal_baseline,
    symmetric_pgpe_gradient,
)

__all__ = ["one_thread", "stream_seed", "Method", "METHODS", "CH3_METHODS", "fixed_rho_gradients", "ToyRun", "train_toy"]

DTYPE = torch.float64


@dataclass(frozen=True)
class Method:
    """A method row of Table 3.1."""

    name: str
    family: Literal["reinforce", "pgpe"]
    baseline: Literal["none", "moving", "optimal"]
    symmetric: bool = False


CH3_METHODS = (
    Method("REINFORCE", "reinforce", "none"),
    Method("REINFORCE-OB", "reinforce", "optimal"),
    Method("PGPE", "pgpe", "none"),
    Method("PGPE-MB", "pgpe", "moving"),
    Method("PGPE-OB", "pgpe", "optimal"),
    Method("PGPE-MB-SyS", "pgpe", "moving", True),
    Method("PGPE-OB-SyS", "pgpe", "optimal", True),
)
METHODS = {m.name: m for m in CH3_METHODS}


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Run torch on one intra-op thread, then restore the setting. These experiments work on small
    tensors; on the shared 2-core machine two threads were up to 70× slower (measured on the
    cart-pole kernels: 86 ms vs 1.3 ms per call with another process busy)."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def stream_seed(seed: int, stream: str) -> int:
    """A seed for one random stream of a run (:func:`pgpe_rl._seeding.derive_seed`): the env and
    the θ/action sampler must never share a seed."""
    return derive_seed(seed, stream)


def _toy_env(n: int, family: str, seed: int, stream: str = "env") -> ToyEnv:
    bound = None if family == "reinforce" else 100.0
    return ToyEnv(n, dtype=DTYPE, seed=stream_seed(seed, stream), state_bound=bound)


def _rewards(trajectories) -> torch.Tensor:
    return trajectories.get(("next", "reward")).squeeze(-1).to(DTYPE)  # [*B, N, T]


def _returns(rewards: torch.Tensor, gammas: list[float]) -> torch.Tensor:
    """[*B, N, T] → [G, *B, N], one return per discount factor from the same rewards."""
    return torch.stack([discounted_return(rewards, g) for g in gammas])


def fixed_rho_gradients(
    method: Method,
    mean: float,
    std: float,
    *,
    runs: int,
    episodes: int,
    horizon: int,
    gammas: list[float],
    seed: int,
    xi: float = 0.1,
    mb_warmup: int = 100,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``runs`` independent gradient estimates of ``method``, each from ``episodes`` episodes, at
    μ = η = ``mean``, σ = τ = ``std`` (d = 1), for every γ in ``gammas`` (the same episodes: only
    the discounting differs).

    SyS methods draw ``episodes // 2`` symmetric pairs (the same number of episodes, §3.4.1).

    The moving-average state (PGPE-MB, -MB-SyS): ``mb_warmup`` > 0 carries in the state a run would
    have at this ρ — the moving average after ``mb_warmup`` earlier baseline updates (episodes, or
    pairs for SyS) at the same ρ, from independent episodes, starting at b = 0; (1 − ξ)^100 ≈ 3e−5,
    so 100 updates leave it stationary. ``mb_warmup=0``: b(1) = 0 at the measured batch (a run's
    first iteration). The measured batch is drawn first, so both readings see the same episodes.

    Returns:
        ``(g_mean, g_std)``, each ``[G, runs]``: the estimate of ∂J/∂μ (∂J/∂η) and ∂J/∂σ (∂J/∂τ).
    """
    gen = torch.Generator().manual_seed(stream_seed(seed, "sampler"))
    n_g = len(gammas)
    feats = IdentityFeatures(1)
    if method.family == "reinforce":
        mu = torch.full((n_g, runs, 1, 1), mean, dtype=DTYPE)
        sigma = torch.full((n_g, runs, 1), std, dtype=DTYPE)
        batch = collect_gaussian(
            _toy_env(runs * episodes, "reinforce", seed), feats, mu[0], sigma[0], horizon=horizon, gamma=gammas[0], generator=gen
        )
        returns = _returns(_rewards(batch.trajectories), gammas)
        action = batch.records["action"].expand(n_g, *batch.records["action"].shape)
        features = batch.records["features"].expand(n_g, *batch.records["features"].shape)
        if method.baseline == "none":
            b = 0.0
        elif method.baseline == "optimal":
            b = reinforce_optimal_baseline(action, features, mu, sigma, returns)
        else:
            raise ValueError(f"{method.name}: Table 3.1 has no moving-average REINFORCE")
        g = reinforce_gradient(action, features, mu, sigma, returns, b)
        return g.mu[..., 0, 0], g.sigma[..., 0]

    hp = GaussianHyperPolicy(torch.full((runs, 1), mean, dtype=DTYPE), std)
    pairs = episodes // 2
    theta = hp.sample_symmetric(pairs, gen) if method.symmetric else hp.sample(episodes, gen)
    out = collect_linear(_toy_env(runs * theta.shape[-2], "pgpe", seed), feats, theta, horizon=horizon, gamma=gammas[0])
    returns = _returns(_rewards(out.trajectories), gammas)  # [G, runs, N]
    theta_g = theta.expand(n_g, *theta.shape)
    eta = hp.eta.detach().expand(n_g, runs, 1)
    tau = hp.tau.detach().expand(n_g, runs, 1)
    if method.baseline == "none":
        b = 0.0
    elif method.baseline == "optimal":
        b = (symmetric_optimal_baseline if method.symmetric else pgpe_optimal_baseline)(theta_g, returns, eta, tau)
    else:
        # the moving average runs over the returns of the batch (over pair means R̄ₚ for SyS,
        # as PGPELoss does), from the state described above
        per_update = 0.5 * (returns[..., :pairs] + returns[..., pairs:]) if method.symmetric else returns
        state = None
        if mb_warmup > 0:
            wt = hp.sample_symmetric(mb_warmup, gen) if method.symmetric else hp.sample(mb_warmup, gen)
            w = collect_linear(_toy_env(runs * wt.shape[-2], "pgpe", seed, "warmup_env"), feats, wt, horizon=horizon, gamma=gammas[0])
            wr = _returns(_rewards(w.trajectories), gammas)
            if method.symmetric:
                wr = 0.5 * (wr[..., :mb_warmup] + wr[..., mb_warmup:])
            _, state = moving_average_baseline(wr, None, xi)
        b, _ = moving_average_baseline(per_update, state, xi)
    grad = (symmetric_pgpe_gradient if method.symmetric else pgpe_gradient)(theta_g, returns, eta, tau, b)
    return grad.eta[..., 0], grad.tau[..., 0]


@dataclass
class ToyRun:
    """What :func:`train_toy` returns (trial dims ``*B``, I iterations)."""

    mean: torch.Tensor  # [I+1, *B] μ or η along the path (index 0 = the initial value)
    std: torch.Tensor  # [I+1, *B] σ or τ
    grad_var: torch.Tensor | None  # [I, *B] variance over probes of the mean-block estimate, or None


def train_toy(
    method: Method,
    mean0: torch.Tensor,
    std0: float,
    *,
    iterations: int,
    episodes: int,
    horizon: int,
    gamma: float,
    lr: float,
    seed: int,
    probes: int = 1,
    xi: float = 0.1,
    tau_floor: float = 0.05,
    step_rule: Literal["normalized", "fixed"] = "normalized",
) -> ToyRun:
    """Policy-update runs of ``method`` on the toy task from μ₀ = η₀ = ``mean0`` (``[*B]``), σ₀ = τ₀
    = ``std0``, with N = ``episodes`` per iteration (SyS: N/2 pairs), the thesis' normalised step
    ε = ``lr``/‖∇Ĵ‖ over both blocks (``step_rule="fixed"``: a constant ε = ``lr``), and the floor
    0.05 on σ/τ (§3.4.1 footnote).

    ``probes`` = E > 1: at every iterate, E independent estimates (each from its own N episodes and,
    for MB, its own moving-average state carried along the path) are formed at the same ρ; their
    variance is recorded and probe 0's step is the one taken (the path is an ordinary run).
    MB starts from b(1) = 0 at the first iteration and carries its state across iterations, as
    :class:`~pgpe_rl.objectives.PGPELoss` does in training.
    """
    from pgpe_rl.objectives import GaussianReinforceLoss, PGPELoss
    from pgpe_rl.optim import NormalizedGradientAscent

    batch = tuple(mean0.shape)
    full = (*batch, probes)
    n_trials = math.prod(full)
    gen = torch.Generator().manual_seed(stream_seed(seed, "sampler"))
    feats = IdentityFeatures(1)
    env = _toy_env(n_trials * episodes, method.family, seed)
    m0 = mean0.to(DTYPE)[..., None].expand(full)
    if method.family == "pgpe":
        hp = GaussianHyperPolicy(m0[..., None], std0, tau_floor=tau_floor)
        loss = PGPELoss(hp, baseline=method.baseline, symmetric=method.symmetric, weighting="none", xi=xi)
        mean_p, std_p = hp.eta, hp.tau
        key = "loss_pgpe"
    else:
        if method.symmetric:
            raise ValueError("symmetric sampling is a PGPE method")
        hp = LinearGaussianPolicyParams(m0[..., None, None], std0, sigma_floor=tau_floor)
        loss = GaussianReinforceLoss(hp, baseline=method.baseline, weighting="none", xi=xi)
        mean_p, std_p = hp.mu, hp.sigma
        key = "loss_reinforce"
    if step_rule == "normalized":
        opt = NormalizedGradientAscent([mean_p, std_p], lr=lr, trial_dims=len(full))
    elif step_rule == "fixed":  # ρ ← ρ + ε ∇Ĵ with a constant ε (for sensitivity checks)
        opt = torch.optim.SGD([mean_p, std_p], lr=lr)
    else:
        raise ValueError(f"step_rule must be 'normalized' or 'fixed'; got {step_rule!r}")
    means, stds, variances = [m0[..., 0].clone()], [std_p.detach().reshape(full)[..., 0].clone()], []
    for it in range(iterations):
        if method.family == "pgpe":
            theta = hp.sample_symmetric(episodes // 2, gen) if method.symmetric else hp.sample(episodes, gen)
            records = collect_linear(env, feats, theta, horizon=horizon, gamma=gamma, iteration=it).records
        else:
            records = collect_gaussian(env, feats, hp.mu.detach(), hp.sigma.detach(), horizon=horizon, gamma=gamma, iteration=it, generator=gen).records
        opt.zero_grad(set_to_none=True)
        loss(records)[key].backward()
        if probes > 1:
            g_mean = -mean_p.grad.reshape(full)  # the estimate of ∂J/∂μ (∂J/∂η) of every probe
            variances.append(g_mean.var(-1))
        opt.step()
        if method.family == "pgpe":
            hp.clamp_tau_()
        else:
            hp.clamp_sigma_()
        with torch.no_grad():
            if probes > 1:  # every probe continues from probe 0's iterate
                for p in (mean_p, std_p):
                    p.copy_(p.select(len(batch), 0).unsqueeze(len(batch)).clone().expand_as(p))
        means.append(mean_p.detach().reshape(full)[..., 0].clone())
        stds.append(std_p.detach().reshape(full)[..., 0].clone())
    return ToyRun(torch.stack(means), torch.stack(stds), torch.stack(variances) if variances else None)
