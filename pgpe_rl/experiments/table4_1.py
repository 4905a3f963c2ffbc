"""Table 4.1 (§4.3.1, "Justification of Theorem 4.3"): the variance reduction from IW-PGPE to
IW-PGPE-OB, measured, against the lower and upper bounds of Thm 4.3.

N′ = 10 samples are drawn from ρ′ = (−1.6, 1) on the toy task (T = 10, γ = 0.9) and reused to
estimate the gradient at three targets ρ; the variances are over independent trials (100 in the
thesis). As in the thesis, w_min and w_max are the smallest and largest weights observed, and the
rewards lie in (1, 2], so α = 1, β = 2.

Two readings the thesis leaves open, both resolved here and stated in REPRODUCTION.md:
the reduction is measured with the thesis' IW-PGPE-OB (one b* over all of ρ, Thm 4.2, estimated
from the same samples), while the proof of Thm 4.3 bounds the reduction by the baseline optimal
for each block; and the SE of the reduction comes from a bootstrap over trials.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from omegaconf import DictConfig

from pgpe_rl._seeding import derive_seed, derived_generator
from pgpe_rl.estimators import (
    hyper_log_prob,
    iw_pgpe_ob_reduction_bounds,
    log_importance_weights,
    pgpe_gradient,
    pgpe_optimal_baseline,
)
from pgpe_rl.experiments.common import experiment_figure, save_figure, toy_returns, write_csv

__all__ = ["Table41Config", "run"]


@dataclass
class Table41Config:
    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    trials: int = 100
    n_samples: int = 10  # N′
    horizon: int = 10
    gamma: float = 0.9
    sampler: list[float] = field(default_factory=lambda: [-1.6, 1.0])  # ρ′ = (η′, τ′)
    targets: list[list[float]] = field(default_factory=lambda: [[-1.5, 0.5], [-0.8, 0.5], [-0.1, 0.5]])
    bootstrap: int = 2000
    reward_lower: float = 1.0  # α: r = exp(−s²/2 − a²/2) + 1 > 1
    reward_upper: float = 2.0  # β


def _block_var(g: torch.Tensor) -> torch.Tensor:
    """Trace of the covariance over trials (dim −2): ``[..., M, d] → [...]``."""
    return g.var(-2).sum(-1)


#: The sizes ``quick=true`` replaces by the smoke version's (set with it, they would not be used).
QUICK_FIXES = ('trials', 'bootstrap')

def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    m, boot = (20, 200) if cfg.quick else (cfg.trials, cfg.bootstrap)
    n = cfg.n_samples
    dt = torch.float64
    gen = derived_generator(cfg.seed, "theta")  # its own stream: never the env's seed
    eta_p = torch.full((m, 1), cfg.sampler[0], dtype=dt)
    tau_p = torch.full((m, 1), cfg.sampler[1], dtype=dt)
    theta = eta_p.unsqueeze(-2) + tau_p.unsqueeze(-2) * torch.randn(m, n, 1, generator=gen, dtype=dt)
    returns = toy_returns(theta, cfg.horizon, cfg.gamma, seed=derive_seed(cfg.seed, "env"))
    log_q = hyper_log_prob(theta, eta_p, tau_p)
    idx = torch.randint(0, m, (boot, m), generator=gen)
    rows, headline = [], {}
    for eta_v, tau_v in cfg.targets:
        eta, tau = torch.full((m, 1), eta_v, dtype=dt), torch.full((m, 1), tau_v, dtype=dt)
        lw = log_importance_weights(theta, eta, tau, log_q)
        g_iw = pgpe_gradient(theta, returns, eta, tau, log_weights=lw)
        g_ob = pgpe_gradient(theta, returns, eta, tau, pgpe_optimal_baseline(theta, returns, eta, tau, lw), lw)
        red = {b: (_block_var(getattr(g_iw, b)) - _block_var(getattr(g_ob, b))).item() for b in ("eta", "tau")}
        se = {b: (_block_var(getattr(g_iw, b)[idx]) - _block_var(getattr(g_ob, b)[idx])).std().item() for b in ("eta", "tau")}
        w = lw.exp()
        w_min, w_max = w.min().item(), w.max().item()
        bnd = iw_pgpe_ob_reduction_bounds(cfg.reward_lower, cfg.reward_upper, cfg.gamma, cfg.horizon, tau[0], n, w_min, w_max)
        row = {
            "eta": eta_v, "tau": tau_v, "w_min": w_min, "w_max": w_max,
            "lower_eta": float(bnd.lower.eta), "lower_tau": float(bnd.lower.tau),
            "upper_eta": float(bnd.upper.eta), "upper_tau": float(bnd.upper.tau),
            "reduction_eta": red["eta"], "reduction_tau": red["tau"],
            "reduction_eta_se": se["eta"], "reduction_tau_se": se["tau"],
        }
        rows.append(row)
        for b in ("eta", "tau"):
            headline[f"within_bounds_{b}_at_eta{eta_v}"] = bool(row[f"lower_{b}"] <= row[f"reduction_{b}"] <= row[f"upper_{b}"])
    write_csv(f"{out}/table4_1.csv", rows)

    fig, axes = experiment_figure(ncols=2)
    x = torch.arange(len(rows)).tolist()
    labels = [f"η={r['eta']}\nw_max={r['w_max']:.3g}" for r in rows]
    for ax, b, name in ((axes[0, 0], "eta", "η"), (axes[0, 1], "tau", "τ")):
        ax.errorbar(x, [r[f"reduction_{b}"] for r in rows], yerr=[r[f"reduction_{b}_se"] for r in rows], fmt="o", label="measured (± se)")
        ax.plot(x, [r[f"lower_{b}"] for r in rows], "v", label="lower bound (Thm 4.3)")
        ax.plot(x, [r[f"upper_{b}"] for r in rows], "^", label="upper bound (Thm 4.3)")
        ax.set_yscale("log")
        ax.set_xticks(x, labels)
        ax.set_ylabel(f"Var[IW-PGPE] − Var[IW-PGPE-OB], {name} block")
        ax.set_title(f"Table 4.1, {name}: {m} trials, N′ = {n}")
        ax.legend(fontsize=7)
    save_figure(fig, f"{out}/table4_1.png")
    headline["rows"] = rows
    return headline
