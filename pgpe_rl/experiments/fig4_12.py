"""Figs 4.12–4.13 (§4.3.3, "Reaching Task with 4 Degrees of Freedom"): the four methods of Fig 4.9
on the 4-DoF reach (right shoulder pitch, right shoulder roll, right elbow pitch and the waist yaw,
the thesis' "torso yaw"; the target is out of reach of the arm alone).

Writes ``fig4_12.csv`` / ``fig4_12.png`` (Fig 4.12: average expected return over 10 trials
against iterations, mean ± se), ``fig4_12_filmstrip.png`` (Fig 4.13: a typical episode of the
IW-PGPE-OB policy at iteration 50) and ``fig4_12_joints.png`` / ``fig4_12_joints.csv`` (the
joint angles of that episode, for the claim "the robot first adjusts the torso yaw joint, and
then uses the right arm").

"Waist first" is measured per trial on the final mean policy: for each joint, the first step at
which it has covered half of its net displacement over the episode (``t_half``); the waist turns
first when its ``t_half`` is below every arm joint's. The number of iterations (50, as for 2-DoF)
is not in the text we have: Fig 4.13 shows the policy at the 50th iteration as the learned one.
Shared choices: ``reaching.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np
from omegaconf import DictConfig

from pgpe_rl.experiments.common import experiment_figure, save_figure, write_csv
from pgpe_rl.experiments.reach_report import reach_report
from pgpe_rl.experiments.reaching import (  # check_config: the recipe's checks (check_recipe_config)
    QUICK_FIXES,
    ReachingConfig,
    check_config,
    learned_policy_film,
    train_and_report,
)

__all__ = ["Fig412Config", "run", "half_displacement_step"]

WAIST = "waist_yaw"


@dataclass
class Fig412Config(ReachingConfig):
    pass


def half_displacement_step(angles: np.ndarray, min_displacement: float) -> Optional[int]:
    """The first step t ≥ 1 at which a joint's angle ``angles[t]`` (``[T + 1]``, from the initial
    pose at t = 0) has covered half of its net displacement ``angles[T] − angles[0]``; None if
    the net displacement is below ``min_displacement`` [rad] (the joint does not move)."""
    net = angles[-1] - angles[0]
    if abs(net) < min_displacement:
        return None
    progress = (angles - angles[0]) / net
    return int(np.flatnonzero(progress[1:] >= 0.5)[0] + 1)


def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    size, runs, headline = train_and_report(cfg, out, "fig4_12", "Fig 4.12: reaching with 4 DoF")
    # does the learned policy reach? every method at iterations 20, 50 and the end
    headline["reach"] = reach_report(cfg, out, size, runs, "fig4_12", "Fig 4.12")

    film = learned_policy_film(cfg, size, runs[cfg.film_method], f"{out}/fig4_12_filmstrip.png", "Fig 4.13")
    headline["filmstrip"] = film["summary"]

    # the order of the joints' motions, for every trial's final mean policy
    env, td = film["env"], film["rollout"]
    from pgpe_rl.envs.render import episode_qpos

    names = list(env.task.joints)
    cols = [env.model.joint(n).qposadr[0] for n in names]
    min_move = np.deg2rad(5.0)  # a joint that moves less than 5° over the episode "does not move"
    per_trial = []
    for j in range(len(film["returns"])):
        q = episode_qpos(env, td, j)[:, cols]  # [T + 1, k]
        t_half = {n: half_displacement_step(q[:, c], min_move) for c, n in enumerate(names)}
        arm = [t for n, t in t_half.items() if n != WAIST and t is not None]
        waist = t_half[WAIST]
        per_trial.append({
            "t_half": t_half, "final_angles_deg": {n: round(float(np.rad2deg(q[-1, c])), 1) for c, n in enumerate(names)},
            "waist_first": bool(waist is not None and arm and waist < min(arm)),
        })
    i = film["trial"]
    headline["joint_order"] = {
        "typical_trial": per_trial[i],
        "trials_waist_first": sum(p["waist_first"] for p in per_trial),
        "trials_waist_turns": sum(p["t_half"][WAIST] is not None for p in per_trial),
        "per_trial": per_trial,
    }
    q = film["qpos"][:, cols]
    t = np.arange(q.shape[0])
    write_csv(f"{out}/fig4_12_joints.csv", [{"step": int(s), **{f"{n}_deg": float(np.rad2deg(q[s, c])) for c, n in enumerate(names)},
                                             "distance": float(film["distance"][i, s - 1]) if s else float("nan")} for s in t])
    fig, axes = experiment_figure(ncols=2, size=(5.0, 3.4))
    ax, axd = axes[0, 0], axes[0, 1]
    for c, n in enumerate(names):
        ax.plot(t, np.rad2deg(q[:, c]), label=n)
    ax.set(xlabel="time step", ylabel="joint angle [deg]", title=f"joint angles, trial {i}")
    ax.set_xlim(0, min(40, t[-1]))
    ax.legend(fontsize=7)
    axd.plot(t[1:], film["distance"][i], color="k")
    axd.set(xlabel="time step", ylabel="distance [m]", title="hand–target distance")
    axd.set_xlim(0, min(40, t[-1]))
    for a in (ax, axd):
        a.grid(alpha=0.3)
    fig.suptitle(f"Fig 4.13 (numbers): {runs[cfg.film_method].label}, final policy, 4-DoF reach", fontsize=10)
    save_figure(fig, f"{out}/fig4_12_joints.png")
    return headline
