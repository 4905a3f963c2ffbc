"""Does the learned policy reach? Per method of a reaching recipe (Figs 4.9–4.15), the mean
policies θ = η of every trial at iterations 20 and 50 (issue 15: "the fraction of trials within
5 cm at iterations 20 and 50, per method") and at the end, rolled out once (the task is
deterministic), with:

* ``reach_step``: the first step from which the hand stays within ``reach_radius`` of the target
  to the end of the episode (:func:`pgpe_rl.experiments.reaching.reach_step`), or none;
* the fraction of trials that reach **within 10 steps** (Fig 4.11's "within only 10 time steps")
  and the fraction that reach at all;
* the looser count of trials whose hand *passes* within ``reach_radius`` by step 10, whether or
  not it stays (``first_step``);
* the hand–target distance at every step, mean ± se over the trials (the distance curves).

The parameters at an intermediate iteration are those the full run kept there
(``train(..., params_at=...)``); a run without them (another caller) gets them from the same
config stopped there (:func:`pgpe_rl.experiments.reaching.train_snapshot`, the first part of the
full run, bit for bit, by counter-based seeding). Outputs: ``<id>_reach.csv`` (a row per method,
iteration and trial), ``<id>_distance.csv`` (the curves) and ``<id>_distance.png``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from omegaconf import DictConfig

from pgpe_rl.experiments.common import experiment_figure, save_figure, write_csv
from pgpe_rl.experiments.reaching import (
    REACH_ITERATIONS,
    MethodRun,
    mean_policy_rollout,
    mean_policy_theta,
    reach_step,
    train_snapshot,
)

__all__ = ["REACH_ITERATIONS", "REACH_WITHIN_STEPS", "reach_report"]
#: "the policy ... leads the right hand to the target object within only 10 time steps" (Fig 4.11)
REACH_WITHIN_STEPS = 10


def _distances(run: MethodRun, params) -> tuple[np.ndarray, np.ndarray]:
    _, td, returns = mean_policy_rollout(run.cfg, mean_policy_theta(params))
    return td.get(("next", "distance"))[..., 0].double().numpy(), returns.double().numpy()


def reach_report(cfg: DictConfig, out: str, size: dict[str, Any], runs: dict[str, MethodRun], rid: str,
                 title: str) -> dict[str, Any]:
    """Reach statistics of every method's mean policies (see the module docstring); returns the
    JSON part ``{label: {iteration: {...}}}`` and writes the CSVs and the figure."""
    final = size["iterations"]
    iterations = sorted({i for i in REACH_ITERATIONS if 0 < i < final} | {final})
    rows, curves, summary = [], [], {}
    per_iteration: dict[int, dict[str, tuple[np.ndarray, np.ndarray]]] = {i: {} for i in iterations}
    for algo, run in runs.items():
        summary[run.label] = {}
        for it in iterations:
            kept = getattr(run.result, "params_at", {}) or {}
            if it == final or it in kept:  # the full run's own parameters
                params, source = (run.result.params if it == final else kept[it]), "full run"
            else:
                snap, same = train_snapshot(cfg, out, size, algo, it, run)
                params = snap.result.params
                source = "snapshot run, " + ("equal to" if same else "NOT equal to") + " the full run's evaluation"
            d, returns = _distances(run, params)
            steps = [reach_step(d[i], cfg.reach_radius) for i in range(len(d))]
            first = [reach_step(d[i], cfg.reach_radius, stay=False) for i in range(len(d))]
            m = len(d)
            for i, s in enumerate(steps):
                rows.append({"method": run.label, "iteration": it, "trial": i, "reach_step": "" if s is None else s,
                             "first_step": "" if first[i] is None else first[i],
                             "final_distance": float(d[i, -1]), "min_distance": float(d[i].min()),
                             "mean_policy_return": float(returns[i])})
            mean = d.mean(0)
            se = d.std(0, ddof=1) / np.sqrt(m) if m > 1 else np.zeros_like(mean)
            per_iteration[it][run.label] = (mean, se)
            curves += [{"method": run.label, "iteration": it, "step": t + 1, "distance_mean": float(mean[t]),
                        "distance_se": float(se[t])} for t in range(len(mean))]
            within = sum(s is not None and s <= REACH_WITHIN_STEPS for s in steps)
            summary[run.label][str(it)] = {
                "trials": m,
                f"reach_within_{REACH_WITHIN_STEPS}_steps": within,
                "reach_at_all": sum(s is not None for s in steps),
                f"pass_within_{REACH_WITHIN_STEPS}_steps": sum(f is not None and f <= REACH_WITHIN_STEPS for f in first),
                "fraction_within_10_steps": within / m,
                "final_distance_median": float(np.median(d[:, -1])),
                "reach_step_per_trial": steps,
                "params_from": source,
            }
    write_csv(f"{out}/{rid}_reach.csv", rows)
    write_csv(f"{out}/{rid}_distance.csv", curves)
    fig, axes = experiment_figure(ncols=len(iterations), size=(4.2, 3.4))
    for ax, it in zip(axes[0], iterations):
        for label, (mean, se) in per_iteration[it].items():
            t = np.arange(1, len(mean) + 1)
            within = summary[label][str(it)][f"reach_within_{REACH_WITHIN_STEPS}_steps"]
            line, = ax.plot(t, mean, label=f"{label} ({within}/{summary[label][str(it)]['trials']})")
            ax.fill_between(t, np.maximum(mean - se, 0), mean + se, color=line.get_color(), alpha=0.15)
        ax.axhline(cfg.reach_radius, color="k", lw=0.8, ls=":")
        ax.set(xscale="log", xlabel="time step", ylabel="hand–target distance [m]", title=f"iteration {it}")
        ax.legend(fontsize=7, title=f"reach ≤ {REACH_WITHIN_STEPS} steps", title_fontsize=7)
    fig.suptitle(f"{title}: mean policies, mean ± se over trials", fontsize=10)
    save_figure(fig, f"{out}/{rid}_distance.png")
    return summary
