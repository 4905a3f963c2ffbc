"""Fig. 3.3 (§3.4.1): paths of (η, τ) over 50 iterations of PGPE-MB and PGPE-OB on the contour of
the expected return J(η, τ), toy task, N = 10, T = 10, η₀ ∈ {−1.6, −0.8, −0.1}, τ₀ = 1.

Open readings, resolved: J(η, τ) is computed exactly (closed form of E[R|θ] and a 1-D integral
over θ, :mod:`pgpe_rl.experiments.toy_exact`; checked against Monte Carlo in the tests) rather than
by Monte Carlo on the grid; the thesis shows one path per start, we run ``runs`` paths per start
(batched) and draw run 0 bold and the others faint, so the figure is not one lucky draw; the
step is ε = 0.1/‖∇Ĵ‖ and τ's floor 0.05; γ = 0.9 as everywhere in §3.4.1. PGPE-MB starts from
b(1) = 0 and carries its state across iterations (ξ = 0.1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from omegaconf import DictConfig

from pgpe_rl.experiments.ch3_toy import DTYPE, METHODS, one_thread, stream_seed, train_toy
from pgpe_rl.experiments.common import experiment_figure, save_figure, write_csv
from pgpe_rl.experiments.toy_exact import toy_pgpe_expected_return

__all__ = ["Fig33Config", "run"]


@dataclass
class Fig33Config:
    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    runs: int = 20  # paths per start (the thesis draws one)
    episodes: int = 10
    horizon: int = 10
    gamma: float = 0.9
    iterations: int = 50
    eta0: list[float] = field(default_factory=lambda: [-1.6, -0.8, -0.1])
    tau0: float = 1.0
    lr: float = 0.1
    step_rule: str = "normalized"  # normalized: ε = lr/‖∇Ĵ‖ (the thesis, §4.3.1) | fixed: ε = lr
    xi: float = 0.1
    methods: list[str] = field(default_factory=lambda: ["PGPE-MB", "PGPE-OB"])
    eta_range: list[float] = field(default_factory=lambda: [-2.4, 0.6])
    tau_range: list[float] = field(default_factory=lambda: [0.05, 1.6])
    grid: list[int] = field(default_factory=lambda: [121, 63])  # contour points (η, τ)
    near: float = 0.2  # a path "is at the maximum" when its final (η, τ) is within this distance


#: The sizes ``quick=true`` replaces by the smoke version's (set with it, they would not be used).
QUICK_FIXES = ('runs', 'iterations', 'grid')

def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    with one_thread():  # small tensors on a shared 2-core machine: one thread is far faster
        return _run(cfg, out)


def _run(cfg: DictConfig, out: str) -> dict[str, Any]:
    runs, iters, (ge, gt) = (3, 5, (25, 13)) if cfg.quick else (cfg.runs, cfg.iterations, cfg.grid)
    etas = torch.linspace(cfg.eta_range[0], cfg.eta_range[1], ge, dtype=DTYPE)
    taus = torch.linspace(cfg.tau_range[0], cfg.tau_range[1], gt, dtype=DTYPE)
    surface = toy_pgpe_expected_return(etas[None, :], taus[:, None], cfg.horizon, cfg.gamma)  # [τ, η]
    k = int(surface.argmax())
    star = (etas[k % ge].item(), taus[k // ge].item())
    j_star = surface.max().item()

    starts = torch.tensor(list(cfg.eta0), dtype=DTYPE)
    mean0 = starts[:, None].expand(len(starts), runs)  # [starts, runs]
    paths, rows, headline = {}, [], {"maximum_eta": star[0], "maximum_tau": star[1], "J_max": j_star}
    for name in cfg.methods:
        res = train_toy(
            METHODS[name], mean0, cfg.tau0, iterations=iters, episodes=cfg.episodes, horizon=cfg.horizon,
            gamma=cfg.gamma, lr=cfg.lr, seed=stream_seed(cfg.seed, name), xi=cfg.xi, step_rule=cfg.step_rule,
        )
        j = toy_pgpe_expected_return(res.mean, res.std, cfg.horizon, cfg.gamma)  # [I+1, starts, runs]
        paths[name] = (res.mean, res.std)
        for it in range(iters + 1):
            for s, e0 in enumerate(cfg.eta0):
                for r in range(runs):
                    rows.append({"method": name, "eta0": e0, "run": r, "iteration": it,
                                 "eta": res.mean[it, s, r].item(), "tau": res.std[it, s, r].item(), "J": j[it, s, r].item()})
        dist = torch.hypot(res.mean[-1] - star[0], res.std[-1] - star[1])  # [starts, runs]
        step = torch.hypot(res.mean.diff(dim=0), res.std.diff(dim=0)).sum(0)
        net = torch.hypot(res.mean[-1] - res.mean[0], res.std[-1] - res.std[0])
        headline[f"{name}_final_distance_to_max_mean"] = dist.mean().item()
        headline[f"{name}_fraction_near_max"] = (dist < cfg.near).double().mean().item()
        headline[f"{name}_final_J_gap_mean"] = (j_star - j[-1]).mean().item()
        headline[f"{name}_final_J_gap_se"] = ((j_star - j[-1]).std() / (j[-1].numel() ** 0.5)).item()
        headline[f"{name}_net_displacement_over_path_length"] = (net / step).mean().item()
        for s, e0 in enumerate(cfg.eta0):
            headline[f"{name}_eta0={e0}_fraction_near_max"] = (dist[s] < cfg.near).double().mean().item()
    write_csv(f"{out}/fig3_3.csv", rows)

    fig, axes = experiment_figure(ncols=len(cfg.methods), size=(5.0, 4.0))
    colors = ["tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple"]
    for ax, name in zip(axes[0], cfg.methods):
        cs = ax.contourf(etas.numpy(), taus.numpy(), surface.numpy(), levels=20, cmap="Greys")
        ax.contour(etas.numpy(), taus.numpy(), surface.numpy(), levels=20, colors="k", linewidths=0.3)
        fig.colorbar(cs, ax=ax, label="expected return J(η, τ)")
        eta_p, tau_p = paths[name]
        for s, e0 in enumerate(cfg.eta0):
            c = colors[s % len(colors)]
            for r in range(1, runs):
                ax.plot(eta_p[:, s, r].tolist(), tau_p[:, s, r].tolist(), color=c, lw=0.5, alpha=0.25)
            ax.plot(eta_p[:, s, 0].tolist(), tau_p[:, s, 0].tolist(), color=c, lw=1.5, marker=".", ms=3, label=f"η₀ = {e0} (run 0)")
        ax.plot([star[0]], [star[1]], "*", color="gold", mec="k", ms=12, label="maximum")
        ax.set_xlim(*cfg.eta_range)
        ax.set_ylim(0.0, cfg.tau_range[1])
        ax.set_xlabel("η (mean parameter)")
        ax.set_ylabel("τ (deviation parameter)")
        ax.set_title(f"Fig. 3.3, {name}: N={cfg.episodes}, T={cfg.horizon}, {iters} it.; faint: runs 1–{runs - 1}", fontsize=8)
        ax.legend(fontsize=7, loc="upper right")
    save_figure(fig, f"{out}/fig3_3.png")
    return headline
