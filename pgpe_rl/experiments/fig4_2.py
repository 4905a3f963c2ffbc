"""Figure 4.2 (§4.3.1): the largest importance weight among the reused samples, over
iterations, averaged over 20 runs — (a) for IW-PGPE, (b) for IW-PGPE-OB.

At iteration L the reused samples are D^{1:L} and their weights w(θ) = p(θ|ρ_L)/p(θ|ρ_l); the
figure's quantity is max over D^{1:L} of w (≥ 1: the newest samples have w = 1).

Choices the thesis leaves open, each also in docs/reproduction/fig4_2.md:

* The runs are learning runs, each method following its own estimate (Figure 4.2 has one panel
  per method, and the weights would be identical for IW-PGPE and IW-PGPE-OB if ρ followed a
  common path), in the setup of Fig. 4.1/4.5: N = 10, T = 10, 20 iterations, η₁ ~ N(0, 1) per
  run, τ₁ = 1, the same 20 η₁ for every series.
* As a third series we also follow Fig. 4.1's protocol (ρ moved along the true gradient from
  10 000 on-policy samples, one set of N = 10 reused samples per run), where the two methods
  share their weights.
* "Average" is the mean over runs; max weights are heavy-tailed, so the median is written too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from omegaconf import DictConfig

from pgpe_rl.experiments.common import experiment_figure, save_figure, write_csv
from pgpe_rl.experiments.toy_reuse import METHOD_STYLE, TOY_METHODS, generator, learn, stream_seed

__all__ = ["Fig42Config", "run"]


@dataclass
class Fig42Config:
    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    runs: int = 20
    n_samples: int = 10
    horizon: int = 10
    gamma: float = 0.9
    iterations: int = 20
    true_samples: int = 10_000  # for the Fig. 4.1-protocol series
    step: float = 0.1
    tau_floor: float = 0.05
    tau0: float = 1.0
    methods: list[str] = field(default_factory=lambda: ["IW-PGPE", "IW-PGPE-OB"])


TRUE_PATH = "true-gradient path"  # the Fig. 4.1-protocol series


#: The sizes ``quick=true`` replaces by the smoke version's (set with it, they would not be used).
QUICK_FIXES = ('runs', 'iterations', 'true_samples')

def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    runs, iters, n_true = (4, 5, 500) if cfg.quick else (cfg.runs, cfg.iterations, cfg.true_samples)
    dt = torch.float64
    eta0 = torch.randn(runs, 1, generator=generator(cfg.seed, "eta0"), dtype=dt)  # η₁ ~ N(0, 1) per run
    tau0 = torch.full((runs, 1), cfg.tau0, dtype=dt)
    kw = dict(n=cfg.n_samples, iterations=iters, horizon=cfg.horizon, gamma=cfg.gamma, step=cfg.step, tau_floor=cfg.tau_floor)
    series: dict[str, torch.Tensor] = {}
    for name in cfg.methods:  # learning runs: each method follows its own estimate (one panel each)
        series[name] = learn(TOY_METHODS[name], eta0, tau0, seed=stream_seed(cfg.seed, "learn", 0), **kw).max_weight
    series[TRUE_PATH] = learn(
        TOY_METHODS["IW-PGPE"], eta0, tau0, seed=stream_seed(cfg.seed, "true_path", 0), follow_true_gradient=n_true, **kw
    ).max_weight
    rows = []
    for name, w in series.items():  # w: [I, runs]
        for it in range(iters):
            rows.append({
                "iteration": it + 1, "series": name, "mean_max_weight": w[it].mean().item(),
                "se": (w[it].std() / runs**0.5).item() if runs > 1 else 0.0,
                "median_max_weight": w[it].median().item(), "runs": runs,
            })
    write_csv(f"{out}/fig4_2.csv", rows)

    fig, axes = experiment_figure(ncols=len(cfg.methods), size=(4.6, 3.6))
    x = list(range(1, iters + 1))
    ref = series[TRUE_PATH]
    for ax, name, tag in zip(axes[0], cfg.methods, "abcdef"):
        w = series[name]
        se = w.std(-1) / runs**0.5
        ax.errorbar(x, w.mean(-1).tolist(), yerr=se.tolist(), color=METHOD_STYLE[name][0], capsize=2, label=f"{name} (own updates), mean ± se")
        ax.plot(x, w.median(-1).values.tolist(), color=METHOD_STYLE[name][0], ls=":", label="median")
        ax.plot(x, ref.mean(-1).tolist(), color="k", lw=0.8, ls="--", label="mean, ρ along the true gradient")
        ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel(r"max importance weight over $D^{1:L}$")
        ax.set_title(f"({tag}) {name}, {runs} runs")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    save_figure(fig, f"{out}/fig4_2.png")

    headline: dict[str, Any] = {"runs": runs, "iterations": iters}
    for name, w in series.items():
        m = w.mean(-1)
        headline[f"first_{name}"], headline[f"last_{name}"] = m[0].item(), m[-1].item()
        # how steadily the mean grows: the fraction of iterations at which it went up
        headline[f"frac_increasing_{name}"] = (m[1:] > m[:-1]).double().mean().item() if iters > 1 else float("nan")
    return headline
