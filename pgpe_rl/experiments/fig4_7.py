"""Figure 4.7 (§4.3.2): average expected return over 10 trials against policy-update iterations
on mountain car, for the 7 methods the thesis compares.

Setup (the thesis): N = 10 episodes of T = 40 steps per iteration, γ = 0.95, ε = 1/‖∇Ĵ‖ (c = 1),
η₀ ~ N(0, I), τ₀ = 1 (σ₀ = 1 for the Gaussian policy of the REINFORCE family), every earlier
sample reused by the reuse methods, the expected return of each trial over 100 fresh test
episodes. Each method is one call of :func:`pgpe_rl.train.train` on the packaged configs
(``configs/algo/<method>.yaml`` on ``configs/env/mountain_car.yaml``), its 10 trials batched.

Choices the thesis leaves open, stated here and in ``docs/reproduction/fig4_7.md``:

* **iterations**: the axis of Fig 4.7 is not in the text we have; 100 iterations (1000 training
  episodes per trial) are the default, and the test return is evaluated every 5 iterations (and
  at 0), which leaves training unchanged (the loop's randomness is counter-based);
* **all methods start from the same draws**: the same seed gives every method the same initial
  η₀ (PGPE) and μ₀ (Gaussian policy) per trial;
* the comparators' own open choices (R³'s reward transform and ν, eNAC's ridge) are those of
  their configs (see ``configs/algo/r3.yaml``, ``tiw_enac.yaml``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from omegaconf import DictConfig

from pgpe_rl.experiments.common import (
    check_train_overrides,
    compose_train_config,
    experiment_figure,
    save_figure,
    start_over,
    write_csv,
)

__all__ = ["Fig47Config", "METHODS", "run"]

#: The 7 methods of §4.3.2, as ``configs/algo`` names, in the thesis' order.
METHODS = ["tiw_enac", "iw_reinforce_ob", "r3", "pgpe_ob", "niw_pgpe_ob", "iw_pgpe", "iw_pgpe_ob"]


@dataclass
class Fig47Config:
    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    trials: int = 10
    episodes: int = 10  # N
    iterations: int = 100
    eval_every: int = 5
    eval_episodes: int = 100
    # further overrides applied to every method's training config, on the command line
    # 'overrides=["env.force_bound=0.25"]' (keys the recipe sets itself, trials etc., are refused)
    overrides: list[str] = field(default_factory=list)


def _label(name: str) -> str:
    return name.replace("R3", "R³")


#: The sizes ``quick=true`` replaces by the smoke version's (set with it, they would not be used).
QUICK_FIXES = ('trials', 'iterations', 'eval_every', 'eval_episodes')

def _sizes(cfg: DictConfig) -> tuple[int, int, int, int]:
    if cfg.quick:
        return 2, 3, 3, 5
    return cfg.trials, cfg.iterations, cfg.eval_every, cfg.eval_episodes


def _own_overrides(cfg: DictConfig, method: str) -> list[str]:
    """What the recipe sets in every method's training config (``cfg.overrides`` come after)."""
    trials, iterations, eval_every, eval_episodes = _sizes(cfg)
    return [f"algo={method}", "env=mountain_car", "logger=none", f"seed={cfg.seed}", f"trials={trials}",
            f"episodes={cfg.episodes}", f"iterations={iterations}", f"eval_every={eval_every}",
            f"eval_episodes={eval_episodes}", f"checkpoint_every={max(iterations, 1)}"]


def check_config(cfg: DictConfig) -> None:
    """``overrides`` before anything runs (:func:`check_recipe_config` calls it)."""
    if cfg.overrides:
        check_train_overrides("overrides", _own_overrides(cfg, cfg.methods[0]), cfg.overrides,
                              lambda o: compose_train_config(*o))


def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    trials, iterations, eval_every, eval_episodes = _sizes(cfg)
    from pgpe_rl.train import train

    curves: dict[str, dict[str, torch.Tensor]] = {}
    rows: list[dict[str, Any]] = []
    for method in cfg.methods:
        tcfg = compose_train_config(*_own_overrides(cfg, method), *cfg.overrides)
        run_dir = os.path.join(out, "runs", method)
        start_over(run_dir)  # a rerun into the same out_dir regenerates the run
        res = train(tcfg, run_dir=run_dir)
        name = str(tcfg.algo.name)
        y = res.expected_return.to(torch.float64)  # [E, M]
        ym = res.mean_policy_return.to(torch.float64)
        se = y.std(-1) / math.sqrt(trials) if trials > 1 else torch.zeros(y.shape[0], dtype=torch.float64)
        sem = ym.std(-1) / math.sqrt(trials) if trials > 1 else torch.zeros(ym.shape[0], dtype=torch.float64)
        curves[name] = {"steps": res.eval_steps, "mean": y.mean(-1), "se": se, "trials": y}
        for i, step in enumerate(res.eval_steps.tolist()):
            rows.append({
                "iteration": int(step), "method": name, "mean": float(y[i].mean()), "se": float(se[i]),
                "mean_policy_mean": float(ym[i].mean()), "mean_policy_se": float(sem[i]),
            })
    write_csv(f"{out}/fig4_7.csv", rows)

    fig, axes = experiment_figure(size=(7.0, 4.6))
    ax = axes[0, 0]
    for name, c in curves.items():
        x = c["steps"].tolist()
        ax.plot(x, c["mean"].tolist(), label=_label(name), lw=2.0 if name == "IW-PGPE-OB" else 1.2)
        ax.fill_between(x, (c["mean"] - c["se"]).tolist(), (c["mean"] + c["se"]).tolist(), alpha=0.2)
    ax.set_xlabel(f"iteration (policy updates; N = {cfg.episodes} episodes each)")
    ax.set_ylabel(f"expected return ({eval_episodes} test episodes)")
    ax.set_title(f"Fig 4.7: mountain car, mean ± se over {trials} trials")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    save_figure(fig, f"{out}/fig4_7.png")
    return _headline(curves)


def _headline(curves: dict[str, dict[str, torch.Tensor]]) -> dict[str, Any]:
    """Final and mean-over-evaluations returns per method, and the three claims of §4.3.2 as
    booleans under stated rules (the thesis states them in words only)."""
    out: dict[str, Any] = {"final": {}, "initial": {}, "mean_over_evaluations": {}, "gain": {}, "gain_se": {}}
    for name, c in curves.items():
        t = c["trials"]
        gain = t[-1] - t[0]
        m = t.shape[-1]
        out["final"][name] = [float(c["mean"][-1]), float(c["se"][-1])]
        out["initial"][name] = float(c["mean"][0])
        out["mean_over_evaluations"][name] = float(c["mean"].mean())
        out["gain"][name] = float(gain.mean())
        out["gain_se"][name] = float(gain.std() / math.sqrt(m)) if m > 1 else 0.0
    names = list(curves)
    if "IW-PGPE-OB" in curves:
        out["claim_iw_pgpe_ob_best_final"] = max(names, key=lambda n: out["final"][n][0]) == "IW-PGPE-OB"
        out["claim_iw_pgpe_ob_best_mean"] = max(names, key=lambda n: out["mean_over_evaluations"][n]) == "IW-PGPE-OB"
    if "R3" in curves:
        # "R³ can not improve the performance over iterations": its gain (final − initial) is
        # within 2 SE of 0, or below a tenth of the best method's gain
        best = max(out["gain"].values())
        g, se = out["gain"]["R3"], out["gain_se"]["R3"]
        out["claim_r3_flat"] = bool(abs(g) <= 2 * se or g <= 0.1 * best)
    if "IW-REINFORCE-OB" in curves and "TIW-eNAC" in curves:
        out["claim_iw_reinforce_ob_beats_tiw_enac_final"] = out["final"]["IW-REINFORCE-OB"][0] > out["final"]["TIW-eNAC"][0]
        out["claim_iw_reinforce_ob_beats_tiw_enac_mean"] = (
            out["mean_over_evaluations"]["IW-REINFORCE-OB"] > out["mean_over_evaluations"]["TIW-eNAC"]
        )
    return out
