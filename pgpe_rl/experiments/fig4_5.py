"""Figure 4.5 (§4.3.1, "Performance of Learned Policies"): expected return over iterations on
the toy task, 20 runs, for PGPE, PGPE-OB, NIW-PGPE, NIW-PGPE-OB, IW-PGPE and IW-PGPE-OB; error
bars are standard errors over runs.

Each method is one call of :func:`pgpe_rl.train.train` on the composed training config
(``algo=<method>``, ``env=toy``), its 20 runs batched as trials: N = 10 episodes of T = 10 per
iteration, η₁ ~ N(0, 1), τ₁ = 1, step 0.1/‖∇ρĴ‖, τ floor 0.05; the expected return of each run
is measured on 100 fresh test episodes (θ ~ p(θ|ρ)) after every iteration. Every method draws
the same 20 η₁ (the training system seeds the initialisation from ``seed`` alone).

Choices the thesis leaves open (also in docs/reproduction/fig4_5.md): the number of iterations
(20, as in Fig. 4.1–4.3's N = 10 runs; the thesis' text speaks of iteration 9 as "saturated"),
and the env's float32 dtype (the training system's default for the toy).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from omegaconf import DictConfig

from pgpe_rl.experiments.common import experiment_figure, save_figure, start_over, write_csv
from pgpe_rl.experiments.toy_reuse import METHOD_STYLE

__all__ = ["Fig45Config", "run", "compose_train_config"]

ALGOS = {
    "PGPE": "pgpe", "PGPE-OB": "pgpe_ob", "NIW-PGPE": "niw_pgpe", "NIW-PGPE-OB": "niw_pgpe_ob",
    "IW-PGPE": "iw_pgpe", "IW-PGPE-OB": "iw_pgpe_ob",
}


@dataclass
class Fig45Config:
    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    runs: int = 20
    iterations: int = 20  # the thesis gives none; 20 as in Figs. 4.1–4.3 with N = 10
    episodes: int = 10  # N per iteration
    eval_episodes: int = 100
    methods: list[str] = field(default_factory=lambda: list(ALGOS))


def compose_train_config(overrides: list[str]) -> DictConfig:
    """The packaged training config (``configs/config.yaml``) with ``overrides``, as the
    ``pgpe-train`` CLI composes it, from inside or outside a running Hydra app."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from pgpe_rl.config import register_configs

    register_configs()
    gh = GlobalHydra.instance()
    if gh.is_initialized():  # inside a recipe: its search path is the same package
        return compose("config", overrides=overrides)
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        return compose("config", overrides=overrides)


#: The sizes ``quick=true`` replaces by the smoke version's (set with it, they would not be used).
QUICK_FIXES = ('runs', 'iterations', 'eval_episodes')

def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    from pgpe_rl.train import train

    runs, iters, n_eval = (3, 3, 10) if cfg.quick else (cfg.runs, cfg.iterations, cfg.eval_episodes)
    curves: dict[str, torch.Tensor] = {}
    for name in cfg.methods:
        tc = compose_train_config([
            f"algo={ALGOS[name]}", "env=toy", "logger=none", f"seed={cfg.seed}", f"trials={runs}",
            f"iterations={iters}", f"episodes={cfg.episodes}", f"eval_episodes={n_eval}",
            f"checkpoint_every={max(iters, 1)}", "algo.explore.tau0=1.0", "algo.explore.eta0_std=1.0",
        ])
        run_dir = os.path.join(out, "runs", ALGOS[name])
        start_over(run_dir)  # a rerun into the same out_dir regenerates the run
        res = train(tc, run_dir=run_dir)
        curves[name] = res.expected_return.to(torch.float64)  # [iters+1, runs]
    rows = []
    for name, y in curves.items():
        for it in range(y.shape[0]):
            rows.append({
                "iteration": it, "method": name, "mean_return": y[it].mean().item(),
                "se": (y[it].std() / runs**0.5).item() if runs > 1 else 0.0, "runs": runs,
            })
    write_csv(f"{out}/fig4_5.csv", rows)

    fig, axes = experiment_figure(size=(6.4, 4.4))
    ax = axes[0, 0]
    for name, y in curves.items():
        color, ls = METHOD_STYLE[name]
        se = y.std(-1) / runs**0.5 if runs > 1 else torch.zeros(y.shape[0])
        ax.errorbar(range(y.shape[0]), y.mean(-1).tolist(), yerr=se.tolist(), color=color, ls=ls, capsize=2, label=name)
    ax.set_xlabel("iteration")
    ax.set_ylabel(f"expected return ({n_eval} test episodes)")
    ax.set_title(f"Figure 4.5: toy task, {runs} runs, N = {cfg.episodes} (mean ± se)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, f"{out}/fig4_5.png")

    headline: dict[str, Any] = {"runs": runs, "iterations": iters}
    for name, y in curves.items():
        m = y.mean(-1)
        headline[f"final_{name}"] = m[-1].item()
        headline[f"final_se_{name}"] = (y[-1].std() / runs**0.5).item() if runs > 1 else 0.0
        headline[f"auc_{name}"] = m[1:].mean().item()  # mean over iterations 1..I: speed and level
    if "IW-PGPE-OB" in curves and runs > 1:
        # the runs of every method start from the same η₁: paired differences at the last iteration
        ob = curves["IW-PGPE-OB"][-1]
        for name, y in curves.items():
            if name != "IW-PGPE-OB":
                d = ob - y[-1]
                headline[f"final_IW-PGPE-OB_minus_{name}"] = [d.mean().item(), (d.std() / runs**0.5).item()]
    headline["best_final"] = max(curves, key=lambda k: curves[k][-1].mean().item())
    headline["best_auc"] = max(curves, key=lambda k: curves[k][1:].mean().item())
    return headline
