"""Figs 4.9–4.11 (§4.3.3, "Reaching Task with 2 Degrees of Freedom"): IW-REINFORCE-OB,
NIW-PGPE-OB, PGPE-OB and IW-PGPE-OB on the 2-DoF reach (right shoulder pitch, right elbow pitch).

Writes ``fig4_9.csv`` / ``fig4_9.png`` (Fig 4.9: average expected return over 10 trials against
iterations, mean ± se), ``fig4_9_traces.csv`` / ``fig4_9_traces.png`` (Fig 4.10: hand–target
distance and control cost per time step of the initial policy and of the IW-PGPE-OB policies at
iterations 20 and 50, means over the 10 trials' mean policies θ = η) and
``fig4_9_filmstrip.png`` (Fig 4.11: a typical episode of the IW-PGPE-OB policy at iteration 50).

The number of iterations is not in the text we have (the figure's axes are lost): 50, the
iteration whose policy the thesis shows as the learned one in Figs 4.10 and 4.11 (and 4.13), and
the thesis says only the 9-DoF task ran longer (400). Shared choices: ``reaching.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from omegaconf import DictConfig

from pgpe_rl.experiments.common import write_csv
from pgpe_rl.experiments.reach_report import reach_report
from pgpe_rl.experiments.reaching import (  # check_config: the recipe's checks (check_recipe_config)
    QUICK_FIXES,
    ReachingConfig,
    check_config,
    learned_policy_film,
    mean_policy_rollout,
    mean_policy_theta,
    reach_step,
    train_snapshot,
    train_and_report,
)

__all__ = ["Fig49Config", "run"]


@dataclass
class Fig49Config(ReachingConfig):
    pass


def _trace_figure(traces: dict[str, tuple[np.ndarray, ...]], path: str, title: str) -> None:
    """Fig 4.10 from ``label -> (distance mean, se, cost mean, se)``: lines and ± se bands."""
    from pgpe_rl.envs.render import plot_traces

    fig = plot_traces({k: (v[0], v[2]) for k, v in traces.items()})
    ax_d, ax_c = fig.axes[:2]
    for (d, dse, c, cse), line_d, line_c in zip(traces.values(), ax_d.get_lines(), ax_c.get_lines()):
        t = np.arange(1, len(d) + 1)
        ax_d.fill_between(t, d - dse, d + dse, color=line_d.get_color(), alpha=0.2)
        # a log axis: keep the band's lower edge positive
        ax_c.fill_between(t, np.maximum(c - cse, c / 10), c + cse, color=line_c.get_color(), alpha=0.2)
    ax_c.set_yscale("log")
    ax_d.set_title("(a) distance (mean ± se over trials)")
    ax_c.set_title("(b) control costs (mean ± se over trials)")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=90)


def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    size, runs, headline = train_and_report(cfg, out, "fig4_9", "Fig 4.9: reaching with 2 DoF")
    # does the learned policy reach? every method at iterations 20, 50 and the end
    headline["reach"] = reach_report(cfg, out, size, runs, "fig4_9", "Fig 4.9")
    its, m = size["iterations"], size["trials"]

    # Fig 4.10: the film method's (IW-PGPE-OB's) policies at 0, the trace iterations, and the end
    film = runs[cfg.film_method]
    label = film.label
    snaps = {}
    consistent = {}
    for it in sorted({0, *size["trace_iterations"]} - {its}):
        snap, same = train_snapshot(cfg, out, size, cfg.film_method, it, film)
        snaps[it], consistent[it] = snap.result.params, same
    snaps[its] = film.result.params
    headline["snapshots_equal_full_run"] = all(consistent.values())
    trace_rows, traces, per_policy = [], {}, {}
    for it, params in sorted(snaps.items()):
        env, td, returns = mean_policy_rollout(film.cfg, mean_policy_theta(params))
        d = td.get(("next", "distance"))[..., 0].double().numpy()
        c = td.get(("next", "control_cost"))[..., 0].double().numpy()
        n = d.shape[0]
        dm, cm = d.mean(0), c.mean(0)
        dse = d.std(0, ddof=1) / np.sqrt(n) if n > 1 else np.zeros_like(dm)
        cse = c.std(0, ddof=1) / np.sqrt(n) if n > 1 else np.zeros_like(cm)
        name = "initial policy" if it == 0 else f"{label}, iteration {it}"
        traces[name] = (dm, dse, cm, cse)
        for t in range(len(dm)):
            trace_rows.append({"policy": name, "iteration": it, "step": t + 1, "distance_mean": float(dm[t]),
                               "distance_se": float(dse[t]), "control_cost_mean": float(cm[t]), "control_cost_se": float(cse[t])})
        reach = [reach_step(d[i], cfg.reach_radius) for i in range(n)]
        per_policy[name] = {
            "iteration": it,
            "mean_policy_return_mean": float(returns.mean()),
            "final_distance_mean": float(dm[-1]),
            "control_cost_sum_mean": float(c.sum(1).mean()),
            "control_cost_sum_after_step1_mean": float(c[:, 1:].sum(1).mean()),
            "reach_step_per_trial": reach,
            "trials_reaching_within_10_steps": sum(r is not None and r <= 10 for r in reach),
            "trials_reaching_at_all": sum(r is not None for r in reach),
        }
    write_csv(f"{out}/fig4_9_traces.csv", trace_rows)
    _trace_figure(traces, f"{out}/fig4_9_traces.png", f"Fig 4.10: 2-DoF reach, mean policies θ = η of {m} trials")
    headline["traces"] = per_policy

    # Fig 4.11: a typical episode of the final policy (the trial with the median return)
    film_out = learned_policy_film(cfg, size, film, f"{out}/fig4_9_filmstrip.png", "Fig 4.11")
    headline["filmstrip"] = film_out["summary"]
    return headline
