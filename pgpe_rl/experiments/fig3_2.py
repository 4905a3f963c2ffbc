"""Fig. 3.2 (§3.4.1, "Variance and Policy Parameter Change through Entire Policy-Update
Process"): the variance of the mean-parameter gradient along 50 policy-update iterations, toy task,
T = 20, N = 10, averaged over 20 repetitions with μ₀ = η₀ ~ U[−3, −0.1] (σ₀ = τ₀ = 1).

"The variance is computed from 50 runs", resolved: at every iterate of a repetition's path, 50
independent estimates ("probes", each from its own N = 10 episodes and, for MB, its own
moving-average state carried along the path) give the variance; probe 0's estimate is the step
taken, so the path is an ordinary run. The alternative — 50 separate runs from the same μ₀ and
the variance across them — would mix in the spread of the runs' own parameters. The 20
repetitions' variances are averaged arithmetically, as the thesis says; the CSV also has their
geometric mean. Step: ε = 0.1/‖∇Ĵ‖ (the thesis' c for the toy), σ/τ floor 0.05.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from omegaconf import DictConfig

from pgpe_rl.experiments.ch3_toy import METHODS, one_thread, stream_seed, train_toy
from pgpe_rl.experiments.common import experiment_figure, save_figure, write_csv

__all__ = ["Fig32Config", "run"]

PANELS = (
    ("(a) REINFORCE", ["REINFORCE", "REINFORCE-OB"]),
    ("(b) PGPE", ["PGPE", "PGPE-MB", "PGPE-OB"]),
    ("(c) PGPE-MB", ["PGPE-MB", "PGPE-MB-SyS"]),
    ("(d) PGPE-OB", ["PGPE-OB", "PGPE-OB-SyS"]),
)


@dataclass
class Fig32Config:
    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    repetitions: int = 20
    probes: int = 50  # the thesis' "50 runs"
    episodes: int = 10  # N (SyS: 5 pairs)
    horizon: int = 20
    gamma: float = 0.9
    iterations: int = 50
    init_low: float = -3.0  # μ₀ = η₀ ~ U[init_low, init_high]
    init_high: float = -0.1
    std0: float = 1.0
    lr: float = 0.1
    xi: float = 0.1
    methods: list[str] = field(default_factory=lambda: list(METHODS))


#: The sizes ``quick=true`` replaces by the smoke version's (set with it, they would not be used).
QUICK_FIXES = ('repetitions', 'probes', 'iterations')

def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    with one_thread():  # small tensors on a shared 2-core machine: one thread is far faster
        return _run(cfg, out)


def _run(cfg: DictConfig, out: str) -> dict[str, Any]:
    reps, probes, iters = (4, 5, 5) if cfg.quick else (cfg.repetitions, cfg.probes, cfg.iterations)
    g = torch.Generator().manual_seed(stream_seed(cfg.seed, "init"))
    # the same μ₀ per repetition for every method
    mean0 = cfg.init_low + (cfg.init_high - cfg.init_low) * torch.rand(reps, generator=g, dtype=torch.float64)
    curves: dict[str, torch.Tensor] = {}
    rows = []
    for name in cfg.methods:
        res = train_toy(
            METHODS[name], mean0, cfg.std0, iterations=iters, episodes=cfg.episodes, horizon=cfg.horizon,
            gamma=cfg.gamma, lr=cfg.lr, seed=stream_seed(cfg.seed, name), probes=probes, xi=cfg.xi,
        )
        v = res.grad_var  # [I, reps]
        curves[name] = v.mean(-1)
        geo = v.log().mean(-1).exp()
        se = v.std(-1) / reps**0.5
        for it in range(iters):
            rows.append({
                "method": name, "iteration": it + 1, "var_mean": curves[name][it].item(), "var_se": se[it].item(),
                "var_geomean": geo[it].item(), "mean_param": res.mean[it, :].mean().item(),
            })
    write_csv(f"{out}/fig3_2.csv", rows)

    headline: dict[str, Any] = {}
    for a, b in (("REINFORCE-OB", "REINFORCE"), ("PGPE-MB", "PGPE"), ("PGPE-OB", "PGPE"), ("PGPE-OB", "PGPE-MB"),
                 ("PGPE-MB-SyS", "PGPE-MB"), ("PGPE-OB", "PGPE-OB-SyS")):
        if a in curves and b in curves:
            headline[f"fraction_of_iterations_{a}<{b}"] = (curves[a] < curves[b]).double().mean().item()
            headline[f"mean_log10_ratio_{a}/{b}"] = (curves[a] / curves[b]).log10().mean().item()
    for name, c in curves.items():
        headline[f"avg_var_{name}"] = c.mean().item()

    fig, axes = experiment_figure(ncols=2, nrows=2, size=(5.0, 3.4))
    x = list(range(1, iters + 1))
    for ax, (title, names) in zip(axes.flatten(), PANELS):
        for name in names:
            if name in curves:
                ax.plot(x, curves[name].tolist(), label=name)
        ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel("variance of the μ/η gradient (log)")
        ax.set_title(f"Fig. 3.2{title}: mean over {reps} repetitions", fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    save_figure(fig, f"{out}/fig3_2.png")
    return headline
