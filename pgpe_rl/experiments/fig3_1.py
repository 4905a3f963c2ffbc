"""Fig. 3.1 (§3.4.1): variance of the gradient estimate with respect to the mean parameter as a
function of the discount factor γ, toy task, in the Table 3.1 setup (μ = η = −1.5, σ = τ = 1,
N = 100, 100 runs).

Open readings, resolved: the figure's T is not stated, so both T of Table 3.1 (10 and 50) are
panels; the methods are the five the text has introduced at that point (REINFORCE, REINFORCE-OB,
PGPE, PGPE-MB, PGPE-OB; the SyS rows come later in §3.4.1 and are in Table 3.1); every γ uses
the same episodes (only the discounting differs), so the curves are smooth in γ and their
differences are not sampling noise between γ values. PGPE-MB's state is as in Table 3.1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from omegaconf import DictConfig

from pgpe_rl.experiments.ch3_toy import METHODS, fixed_rho_gradients, one_thread
from pgpe_rl.experiments.common import experiment_figure, save_figure, write_csv

__all__ = ["Fig31Config", "run"]


@dataclass
class Fig31Config:
    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    runs: int = 100
    episodes: int = 100
    horizons: list[int] = field(default_factory=lambda: [10, 50])
    gammas: list[float] = field(default_factory=lambda: [0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99])
    mean: float = -1.5
    std: float = 1.0
    xi: float = 0.1
    mb_warmup: int = 100
    methods: list[str] = field(default_factory=lambda: ["REINFORCE", "REINFORCE-OB", "PGPE", "PGPE-MB", "PGPE-OB"])


#: The sizes ``quick=true`` replaces by the smoke version's (set with it, they would not be used).
QUICK_FIXES = ('runs', 'episodes')

def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    with one_thread():  # small tensors on a shared 2-core machine: one thread is far faster
        return _run(cfg, out)


def _run(cfg: DictConfig, out: str) -> dict[str, Any]:
    runs, n = (20, 20) if cfg.quick else (cfg.runs, cfg.episodes)
    gammas = list(cfg.gammas)
    rows = []
    var: dict[tuple[str, int], torch.Tensor] = {}
    for horizon in cfg.horizons:
        for name in cfg.methods:
            g_mean, g_std = fixed_rho_gradients(
                METHODS[name], cfg.mean, cfg.std, runs=runs, episodes=n, horizon=horizon, gammas=gammas,
                seed=cfg.seed, xi=cfg.xi, mb_warmup=cfg.mb_warmup,
            )
            v_mean, v_std = g_mean.var(-1), g_std.var(-1)  # [G]; d = 1: the trace is the variance
            var[(name, horizon)] = v_mean
            for gam, a, b in zip(gammas, v_mean.tolist(), v_std.tolist()):
                rows.append({"method": name, "T": horizon, "gamma": gam, "var_eta": a, "var_tau": b})
    write_csv(f"{out}/fig3_1.csv", rows)

    headline: dict[str, Any] = {}
    for horizon in cfg.horizons:
        stacked = torch.stack([var[(m, horizon)] for m in cfg.methods])  # [M, G]
        lowest = [cfg.methods[i] for i in stacked.argmin(0).tolist()]
        headline[f"T{horizon}_lowest_eta_variance_per_gamma"] = lowest
        if "PGPE-OB" in cfg.methods:
            headline[f"T{horizon}_PGPE-OB_lowest_fraction"] = lowest.count("PGPE-OB") / len(gammas)
        for m in cfg.methods:
            v = var[(m, horizon)]
            headline[f"T{horizon}_{m}_var_ratio_gamma_max_over_min"] = (v[-1] / v[0]).item()
            headline[f"T{horizon}_{m}_increasing_steps_fraction"] = (v.diff() > 0).double().mean().item()

    fig, axes = experiment_figure(ncols=len(cfg.horizons), size=(5.0, 3.8))
    rel = math.sqrt(2.0 / (runs - 1))  # relative se of a normal-sample variance
    for ax, horizon in zip(axes[0], cfg.horizons):
        for m in cfg.methods:
            v = var[(m, horizon)]
            style = "--" if m.startswith("REINFORCE") else "-"
            (line,) = ax.plot(gammas, v.tolist(), style, marker="o", ms=3, label=m)
            ax.fill_between(gammas, (v * (1 - rel)).tolist(), (v * (1 + rel)).tolist(), color=line.get_color(), alpha=0.15)
        ax.set_yscale("log")
        ax.set_xlabel("discount factor γ")
        ax.set_ylabel("variance of the μ/η gradient (log scale)")
        ax.set_title(f"Fig. 3.1, T = {horizon}: N = {n}, {runs} runs (band ≈ ± se)", fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    save_figure(fig, f"{out}/fig3_1.png")
    return headline
