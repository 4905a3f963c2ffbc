"""Fig. 3.6 (§3.4.2): cart-pole swing-up, average return over 10 trials against the policy-update
iterations, each trial's return over 100 test episodes; N = 100, T = 40, γ = 0.9.

Every method is one call of the training loop (:func:`pgpe_rl.train.train`) on the packaged
configs (``algo=<method> env=cartpole``), its 10 trials batched. The curve is the mean return of
fresh test episodes with θ ~ p(θ|ρ) (PGPE) or the Gaussian policy (REINFORCE): the training
loop's ``eval/expected_return``.

Choices the thesis leaves open, resolved here (and in ``docs/reproduction/fig3_6.md``):

* the step constant c of ε = c/‖∇Ĵ‖: none is given for cart-pole (the env config's default is
  0.1). With c = 0.1 no method moved off the initial return (≈ −0.95) in 100 iterations (nor
  visibly with c = 1; slowly with 3): the kernels are ≤ 1 and the force needs tens of newtons to
  swing the pole (α = 1/(W + w) = 0.1), while η₀ ~ N(0, 1). We use c = 10 for every method,
  the smallest of {0.1, 1, 3, 10} with visible learning inside the time budget;
* the number of iterations (not given): 200, to fit the 10-minute budget on 2 cores;
* "the initial policy is chosen randomly": η₀ (μ₀) ~ N(0, 1) per coordinate, τ₀ = σ₀ = 1, the same
  draw for every method (the loop's seeded init stream).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from omegaconf import DictConfig

from pgpe_rl.experiments.ch3_toy import one_thread
from pgpe_rl.experiments.common import experiment_figure, save_figure, start_over, write_csv

__all__ = ["Fig36Config", "run"]


@dataclass
class Fig36Config:
    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    trials: int = 10
    episodes: int = 100  # N
    eval_episodes: int = 100  # test episodes per trial and evaluation
    iterations: int = 200
    eval_every: int = 10
    lr: float = 10.0  # c of ε = c/‖∇Ĵ‖ (see the module docstring)
    # algo configs (configs/algo/*.yaml), in the thesis' order
    methods: list[str] = field(default_factory=lambda: ["reinforce", "reinforce_ob", "pgpe", "pgpe_mb", "pgpe_ob", "pgpe_mb_sys", "pgpe_ob_sys"])


def _compose(overrides: list[str]) -> DictConfig:
    """The packaged training config with overrides (inside a running Hydra app, or not)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from pgpe_rl.config import register_configs

    register_configs()
    if GlobalHydra.instance().is_initialized():
        return compose("config", overrides=overrides)
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        return compose("config", overrides=overrides)


#: The sizes ``quick=true`` replaces by the smoke version's (set with it, they would not be used).
QUICK_FIXES = ('trials', 'episodes', 'eval_episodes', 'iterations', 'eval_every')

def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    with one_thread():  # small tensors on a shared 2-core machine: one thread is far faster
        return _run(cfg, out)


def _run(cfg: DictConfig, out: str) -> dict[str, Any]:
    from pgpe_rl.train import train

    trials, n, n_eval, iters, every = (2, 10, 10, 2, 1) if cfg.quick else (cfg.trials, cfg.episodes, cfg.eval_episodes, cfg.iterations, cfg.eval_every)
    methods = list(cfg.methods)
    if cfg.quick:  # one REINFORCE and one PGPE method exercise both paths of the loop
        methods = [m for m in methods if m in ("reinforce_ob", "pgpe_ob_sys")] or methods[:2]
    curves, rows, names = {}, [], {}
    for algo in methods:
        tc = _compose([
            f"algo={algo}", "env=cartpole", "logger=none", f"seed={cfg.seed}", f"trials={trials}", f"episodes={n}",
            f"eval_episodes={n_eval}", f"iterations={iters}", f"eval_every={every}", f"checkpoint_every={iters}",
            f"algo.optim.lr={cfg.lr}",
        ])
        run_dir = os.path.join(out, "runs", algo)
        start_over(run_dir)  # a rerun into the same out_dir regenerates the run
        res = train(tc, run_dir)
        names[algo] = tc.algo.name
        y = res.expected_return.to(torch.float64)  # [E, trials]
        curves[algo] = (res.eval_steps.tolist(), y)
        for k, it in enumerate(res.eval_steps.tolist()):
            rows.append({
                "method": tc.algo.name, "iteration": it, "return_mean": y[k].mean().item(),
                "return_se": (y[k].std() / math.sqrt(trials)).item() if trials > 1 else 0.0,
                "mean_policy_return_mean": res.mean_policy_return[k].mean().item(),
            })
    write_csv(f"{out}/fig3_6.csv", rows)

    final = {names[a]: curves[a][1][-1].mean().item() for a in methods}
    auc = {names[a]: curves[a][1].mean().item() for a in methods}
    headline: dict[str, Any] = {"final_return": final, "mean_return_over_evaluations": auc,
                                "best_final": max(final, key=final.get), "best_mean_over_evaluations": max(auc, key=auc.get)}
    pgpe = [v for k, v in final.items() if k.startswith("PGPE")]
    reinforce = [v for k, v in final.items() if k.startswith("REINFORCE")]
    if pgpe and reinforce:
        headline["every_PGPE_final_above_every_REINFORCE"] = min(pgpe) > max(reinforce)

    fig, axes = experiment_figure(size=(7.0, 4.4))
    ax = axes[0, 0]
    for a in methods:
        x, y = curves[a]
        mean = y.mean(-1)
        se = y.std(-1) / math.sqrt(trials) if trials > 1 else torch.zeros_like(mean)
        (line,) = ax.plot(x, mean.tolist(), ls="--" if names[a].startswith("REINFORCE") else "-", marker="o", ms=2, label=names[a])
        ax.fill_between(x, (mean - se).tolist(), (mean + se).tolist(), color=line.get_color(), alpha=0.15)
    ax.set_xlabel("iteration")
    ax.set_ylabel(f"return over {n_eval} test episodes")
    ax.set_title(f"Fig. 3.6: cart-pole, N={n}, T=40, γ=0.9, c={cfg.lr}, {trials} trials (mean ± se)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    save_figure(fig, f"{out}/fig3_6.png")
    return headline
