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

``--joints`` (4 and 9 DoF) shows, joint by joint, where the learned mean policy's episodes and the
local search's end: the posture at the last step (and which joints' commanded targets lie beyond
their limits, clipped by the env), and two kinematic bounds from it (``pgpe_rl.envs.humanoid
.hand_positions``, coarse-to-fine grids, no dynamics): how close the hand could come moving only
the right arm's joints (the trunk held where it ended), and only the trunk's (waist yaw, torso
roll and pitch, where active; the arm held). A near miss whose arm bound is no better than where
it stopped, and whose trunk bound reaches, is a reach that lacks the trunk's turn.

    MUJOCO_GL=egl python scripts/reach_search_diagnostics.py /tmp/f414_1000 --task reach-9dof --joints
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402

from pgpe_rl.envs.humanoid import HumanoidReachEnv, closest_configuration, hand_positions  # noqa: E402

T, GAMMA, REACH = 100, 0.9, 0.05
ARM = ("right_shoulder_pitch", "right_shoulder_roll", "right_elbow_pitch")
TRUNK = ("waist_yaw", "torso_roll", "torso_pitch")


def episodes(env: HumanoidReachEnv, theta: torch.Tensor) -> TensorDictBase:
    """The T-step episodes (a TensorDict ``[M, T]``) of the linear policies ``theta`` ``[M, 2k·k]``."""
    k = len(env.task.joints)
    return env.rollout_linear(theta.reshape(-1, 2 * k, k), T)


def rollout(env: HumanoidReachEnv, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Discounted returns ``[M]`` and distances ``[M, T]`` of the linear policies ``theta`` ``[M, 2k·k]``."""
    td = episodes(env, theta)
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


def closest_moving(env: HumanoidReachEnv, qpos: np.ndarray, joints: tuple[str, ...]) -> float:
    """The least hand–target distance [m] over the named joints' ranges, every other joint held
    at ``qpos`` ``[nq]`` (``closest_configuration``'s grid search; kinematics only)."""
    free = [env.model.joint(j).qposadr[0] for j in joints]
    return closest_configuration(env.model, env.target, free=free, held=qpos)[1]


def joint_table(task: str, model: str, theta: torch.Tensor, label: str) -> None:
    """The last step's posture of each row of ``theta`` and the arm-only and trunk-only bounds."""
    env = HumanoidReachEnv(task, num_envs=theta.shape[0], dtype=torch.float64, model=model)
    td = episodes(env, theta)
    dist = td["next", "distance"][..., 0]
    qpos = env.qpos()  # after the last step: where each episode ended
    # the last step's commanded targets beyond a limit: the env clips them, so small changes of
    # the gains that feed that joint change nothing (a flat return in those directions)
    target = td["action"][:, -1].numpy() + env.action_origin
    saturated = (target < env.joint_low) | (target > env.joint_high)
    names = list(env.task.joints)
    trunk = tuple(j for j in TRUNK if j in names)
    print(f"\n{label}: the last step's posture [deg; * its commanded target beyond the limit, clipped]"
          " and the kinematic bounds from it [cm]")
    print("trial d100 " + " ".join(f"{j[:14]:>14}" for j in names) + "  arm only  trunk only")
    for i in range(theta.shape[0]):
        angles = [math.degrees(qpos[i, env.model.joint(j).qposadr[0]]) for j in names]
        here = float(np.linalg.norm(hand_positions(env.model, qpos[i : i + 1])[0] - env.target))
        assert abs(here - float(dist[i, -1])) < 1e-6, (here, float(dist[i, -1]))  # qpos is the last step's
        arm = closest_moving(env, qpos[i], ARM)
        body = closest_moving(env, qpos[i], trunk) if trunk else math.nan
        print(f"{i:5d} {100 * dist[i, -1]:4.1f} " + " ".join(f"{a:13.1f}{'*' if c else ' '}" for a, c in zip(angles, saturated[i]))
              + f"  {100 * arm:8.1f}  {100 * body:10.1f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path, help="a recipes/fig4_9.py output directory")
    p.add_argument("--task", default="reach-2dof")
    p.add_argument("--model", default="balanced")
    p.add_argument("--methods", nargs="*", default=None, help="run names under runs/ (default: every PGPE method's)")
    p.add_argument("--smoothed", action="store_true",
                   help="also J(ρ) at each trial's own τ, centred on η and on the local search's θ (256 draws, common random numbers)")
    p.add_argument("--c", type=float, default=0.1, help="the step constant of the run (thesis: 0.1)")
    p.add_argument("--joints", action="store_true",
                   help="also the final postures of η and of the local search's θ, joint by joint, with the arm-only and trunk-only bounds")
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
        if args.joints:
            joint_table(args.task, args.model, eta, f"{method}, the learned mean policy θ = η")
            joint_table(args.task, args.model, found, f"{method}, the local search's θ")
        print(f"reached {int(stay.sum())}/{n}; local search from η reaches {int(found_stay.sum())}/{n};"
              f" median ‖Δρ‖/path {np.median(rho_net.numpy()) / path:.2f}")


if __name__ == "__main__":
    main()
