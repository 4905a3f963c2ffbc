"""Why a reach-2dof search stops short (docs/reaching.md, "Why half of IW-PGPE-OB's trials stop
short"): for each trial of a ``recipes/fig4_9.py`` run directory and each method in it,

* where the mean policy θ = η ends (its return, its hand–target distance at step 10 and 100);
* how far ρ = (η, τ) got: its net displacement from iteration 0 against the length of the path
  the thesis' normalised step allows (ε = c/‖∇ρĴ‖ moves ρ by exactly c per iteration);
* whether the return itself leads from there to a reach: a local (1+λ) random search on the
  deterministic return R(θ) of the mean policy (λ = 64 candidates θ + s·N(0, I) per round, the
  best kept if it raises R, s ← 0.7 s otherwise; s₀ = 0.1, 60 rounds, seed 0), which needs no
  exploration distribution and no gradient estimate. If it reaches from every trial, the model's
  return leads to the target and what stops the learner is its search.

    MUJOCO_GL=egl python recipes/fig4_9.py seed=1000 hydra.run.dir=/tmp/f49_1000
    MUJOCO_GL=egl python scripts/reach_search_diagnostics.py /tmp/f49_1000   # ~1 min per method
    MUJOCO_GL=egl python scripts/reach_search_diagnostics.py /tmp/f49_1000 --methods iw_pgpe_ob --smoothed
    MUJOCO_GL=egl python scripts/reach_search_diagnostics.py /tmp/f412_1000 --task reach-4dof

``--smoothed`` adds J(ρ) at each trial's own τ centred on η and on the local search's θ: whether
the objective the learner climbs also prefers the reach.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from pgpe_rl.envs.humanoid import HumanoidReachEnv  # noqa: E402

T, GAMMA, REACH = 100, 0.9, 0.05


def rollout(env: HumanoidReachEnv, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Discounted returns ``[M]`` and distances ``[M, T]`` of the linear policies ``theta`` ``[M, 2k·k]``."""
    k = len(env.task.joints)
    gains = theta.reshape(-1, 2 * k, k)
    td = env.rollout(T, lambda td: td.set("action", torch.einsum("ni,nij->nj", td["observation"], gains)))
    discount = GAMMA ** torch.arange(T, dtype=torch.float64)
    return (td["next", "reward"][..., 0] * discount).sum(-1), td["next", "distance"][..., 0]


def local_search(task: str, model: str, start: torch.Tensor, candidates: int = 64, rounds: int = 60,
                 step: float = 0.1, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """(1+λ) random search on R(θ) from each row of ``start`` ``[n, d]``, every trial in one batch."""
    n, d = start.shape
    env = HumanoidReachEnv(task, num_envs=n * candidates, dtype=torch.float64, model=model)
    gen = torch.Generator().manual_seed(seed)
    x = start.clone()
    s = torch.full((n, 1), step, dtype=torch.float64)
    best = rollout(env, x.repeat_interleave(candidates, 0))[0].reshape(n, candidates)[:, 0]
    for _ in range(rounds):
        cand = x[:, None] + s[:, :, None] * torch.randn(n, candidates, d, generator=gen, dtype=torch.float64)
        ret = rollout(env, cand.reshape(-1, d))[0].reshape(n, candidates)
        top, j = ret.max(1)
        better = top > best
        x = torch.where(better[:, None], cand[torch.arange(n), j], x)
        best = torch.where(better, top, best)
        s = torch.where(better[:, None], s, 0.7 * s)
    return x, best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path, help="a recipes/fig4_9.py output directory")
    p.add_argument("--task", default="reach-2dof")
    p.add_argument("--model", default="balanced")
    p.add_argument("--methods", nargs="*", default=None, help="run names under runs/ (default: every PGPE method's)")
    p.add_argument("--smoothed", action="store_true",
                   help="also J(ρ) at each trial's own τ, centred on η and on the local search's θ (256 draws, common random numbers)")
    p.add_argument("--c", type=float, default=0.1, help="the step constant of the run (thesis: 0.1)")
    args = p.parse_args()
    runs = args.run_dir / "runs"
    names = args.methods or sorted(q.name for q in runs.iterdir() if (q / "params.pt").exists() and "_it" not in q.name)
    for method in names:
        # The PGPE methods of a recipe start from the same ρ₀ (the same η₀ draws, τ₀ = 1); the recipe
        # keeps iteration 0 only for its filmed method.
        first = runs / f"{method}_it0" if (runs / f"{method}_it0").exists() else next(runs.glob("*_it0"), None)
        start = None if first is None else torch.load(first / "params.pt", weights_only=False)
        end = torch.load(runs / method / "params.pt", weights_only=False)
        if "eta" not in end:  # IW-REINFORCE-OB: a Gaussian policy, no ρ = (η, τ)
            continue
        iterations = int(np.loadtxt(runs / method / "scalars.csv", delimiter=",", skiprows=1, usecols=1).max())
        eta, tau = end["eta"].double(), end["tau"].double()
        n = eta.shape[0]
        env = HumanoidReachEnv(args.task, num_envs=n, dtype=torch.float64, model=args.model)
        ret, dist = rollout(env, eta)
        found, found_ret = local_search(args.task, args.model, eta)
        found_dist = rollout(env, found)[1]  # rollout resets the env: the same batch serves again
        if start is None:  # no iteration-0 parameters kept (fig4_12, fig4_14): no displacement columns
            start = {"eta": torch.full_like(eta, math.nan), "tau": torch.full_like(tau, math.nan)}
        rho_net = torch.cat([eta - start["eta"].double(), tau - start["tau"].double()], 1).norm(dim=1)
        path = args.c * iterations
        print(f"\n{method}: {iterations} iterations, ρ's path {path:.1f}")
        print("trial  R(η)  d10[cm] d100[cm] reached | ‖Δη‖ ‖Δρ‖/path mean τ | local search: R  d10[cm] d100[cm] ‖θ−η‖")
        for i in range(n):
            reached = bool((dist[i, 9:] <= REACH).all())
            print(f"{i:5d} {ret[i]:5.2f} {100 * dist[i, 9]:7.1f} {100 * dist[i, -1]:8.1f} {'yes' if reached else 'no':>7} |"
                  f" {(eta[i] - start['eta'][i].double()).norm():4.2f} {rho_net[i] / path:10.2f} {tau[i].mean():6.2f} |"
                  f" {found_ret[i]:15.2f} {100 * found_dist[i, 9]:7.1f} {100 * found_dist[i, -1]:8.1f} {(found[i] - eta[i]).norm():6.2f}")
        stay = (dist[:, 9:] <= REACH).all(1)
        found_stay = (found_dist[:, 9:] <= REACH).all(1)
        if args.smoothed:
            draws = 256
            env = HumanoidReachEnv(args.task, num_envs=n * draws, dtype=torch.float64, model=args.model)
            noise = torch.randn(n, draws, eta.shape[1], generator=torch.Generator().manual_seed(1), dtype=torch.float64)
            j_eta, j_found = (rollout(env, (c[:, None] + tau[:, None] * noise).reshape(-1, eta.shape[1]))[0]
                              .reshape(n, draws).mean(1) for c in (eta, found))
            print("J at own τ, centred on η:     ", " ".join(f"{v:5.2f}" for v in j_eta))
            print("J at own τ, centred on search:", " ".join(f"{v:5.2f}" for v in j_found),
                  f"(higher on {int((j_found > j_eta).sum())}/{n})")
        print(f"reached {int(stay.sum())}/{n}; local search from η reaches {int(found_stay.sum())}/{n};"
              f" median ‖Δρ‖/path {np.median(rho_net.numpy()) / path:.2f}")


if __name__ == "__main__":
    main()
