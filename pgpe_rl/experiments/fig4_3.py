"""Figure 4.3 (§4.3.1, "Hyper-Parameter Trajectories"): paths of ρ = (η, τ) over the contour
of the expected return J(η, τ) for NIW-PGPE, IW-PGPE and IW-PGPE-OB, from η₁ ∈ {−1.6, −0.8,
−0.1}, τ₁ = 1, with N = 10 for 20 iterations and with N = 1 for 200 iterations (T = 10,
γ = 0.9, step 0.1/‖∇ρĴ‖, τ floor 0.05).

J is computed on a grid by batched Monte Carlo (θ ~ p(θ|ρ), one episode each). The thesis
shows one path per start; we run ``repeats`` independent paths per start (batched), draw the
first one boldly and the others faintly, and measure, over all of them, what "reach the maximum
without detours" means. Choices (also in docs/reproduction/fig4_3.md):

* The vicinity of the maximum is where J ≥ J* − 0.1 (J* − J_min) on the grid (J* its maximum,
  J_min its minimum): fixed before looking at any path.
* "Without detours": iterations until a path first enters the vicinity, divided by the fewest
  steps of length 0.1 that can reach it from the start (Euclidean in (η, τ)); 1 is a straight
  path. Paths that never enter count as not reached.
* The final J of a path is a fresh Monte Carlo estimate at its last ρ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from omegaconf import DictConfig

from pgpe_rl.experiments.common import experiment_figure, toy_returns, write_csv
from pgpe_rl.experiments.toy_reuse import TOY_METHODS, draw_theta, generator, learn, stream_seed

__all__ = ["Fig43Config", "run", "expected_return_grid", "interpolate"]


@dataclass
class Fig43Config:
    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    starts: list[float] = field(default_factory=lambda: [-1.6, -0.8, -0.1])  # η₁
    tau0: float = 1.0
    settings: list[list[int]] = field(default_factory=lambda: [[10, 20], [1, 200]])  # (N, iterations)
    methods: list[str] = field(default_factory=lambda: ["NIW-PGPE", "IW-PGPE", "IW-PGPE-OB"])
    repeats: int = 20  # paths per start (the thesis draws one)
    horizon: int = 10
    gamma: float = 0.9
    step: float = 0.1
    tau_floor: float = 0.05
    grid_eta: list[float] = field(default_factory=lambda: [-2.2, 0.4, 53])  # (low, high, points)
    grid_tau: list[float] = field(default_factory=lambda: [0.05, 1.5, 30])
    grid_episodes: int = 2000  # Monte Carlo episodes per grid point
    final_episodes: int = 2000  # Monte Carlo episodes for J at each path's end
    vicinity: float = 0.1  # the vicinity of the maximum: J ≥ J* − vicinity·(J* − J_min)


def expected_return_grid(eta: torch.Tensor, tau: torch.Tensor, episodes: int, horizon: int, gamma: float, seed: int) -> torch.Tensor:
    """J(η, τ) on the grid ``eta`` × ``tau`` (1-D each), ``[len(eta), len(tau)]``: one batched
    rollout of ``episodes`` episodes per point, θ ~ N(η, τ²)."""
    e, t = torch.meshgrid(eta, tau, indexing="ij")
    theta = draw_theta(e.reshape(-1, 1), t.reshape(-1, 1), episodes, generator(seed, "grid_theta"))
    return toy_returns(theta, horizon, gamma, seed=stream_seed(seed, "grid_env")).mean(-1).reshape(e.shape)


def interpolate(grid: torch.Tensor, eta_axis: torch.Tensor, tau_axis: torch.Tensor, eta: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """Bilinear interpolation of ``grid`` at (η, τ) (any equal shapes), clamped to the grid's box."""

    def locate(axis, x):
        x = x.clamp(axis[0], axis[-1])
        i = torch.searchsorted(axis, x.contiguous()).clamp(1, len(axis) - 1)
        lo, hi = axis[i - 1], axis[i]
        return i, (x - lo) / (hi - lo)

    i, a = locate(eta_axis, eta)
    j, b = locate(tau_axis, tau)
    g = lambda di, dj: grid[i - 1 + di, j - 1 + dj]  # noqa: E731
    return (1 - a) * (1 - b) * g(0, 0) + a * (1 - b) * g(1, 0) + (1 - a) * b * g(0, 1) + a * b * g(1, 1)


#: The sizes ``quick=true`` replaces by the smoke version's (set with it, they would not be used).
QUICK_FIXES = ('repeats', 'settings', 'grid_episodes', 'final_episodes')

def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    dt = torch.float64
    if cfg.quick:
        reps, settings, gpts, gep, fep = 2, [[10, 5], [1, 10]], (14, 8), 200, 200
    else:
        reps, settings, gpts, gep, fep = cfg.repeats, cfg.settings, (cfg.grid_eta[2], cfg.grid_tau[2]), cfg.grid_episodes, cfg.final_episodes
    eta_axis = torch.linspace(cfg.grid_eta[0], cfg.grid_eta[1], int(gpts[0]), dtype=dt)
    tau_axis = torch.linspace(cfg.grid_tau[0], cfg.grid_tau[1], int(gpts[1]), dtype=dt)
    J = expected_return_grid(eta_axis, tau_axis, gep, cfg.horizon, cfg.gamma, cfg.seed)
    j_star, j_min = J.max().item(), J.min().item()
    k = int(J.argmax())
    rho_star = (eta_axis[k // J.shape[1]].item(), tau_axis[k % J.shape[1]].item())
    threshold = j_star - cfg.vicinity * (j_star - j_min)  # "the vicinity of the maximum" (our definition)
    E, T = torch.meshgrid(eta_axis, tau_axis, indexing="ij")
    near = J >= threshold

    starts = torch.tensor(cfg.starts, dtype=dt)
    s = len(starts)
    eta0 = starts.repeat_interleave(reps).unsqueeze(-1)  # trials [s·reps, 1], start-major
    tau0 = torch.full_like(eta0, cfg.tau0)
    # fewest steps of length `step` from each start into the vicinity (Euclidean in (η, τ))
    dist = ((E[near].unsqueeze(0) - starts.unsqueeze(1)).square() + (T[near].unsqueeze(0) - cfg.tau0) ** 2).sqrt().amin(-1)
    min_steps = torch.clamp(torch.ceil(dist / cfg.step), min=1.0)

    rows, paths = [], {}
    for n, iters in settings:
        for name in cfg.methods:
            res = learn(
                TOY_METHODS[name], eta0, tau0, n=n, iterations=iters, horizon=cfg.horizon, gamma=cfg.gamma,
                seed=stream_seed(cfg.seed, f"paths_N{n}"), step=cfg.step, tau_floor=cfg.tau_floor,
            )
            pe, pt = res.eta[..., 0], res.tau[..., 0]  # [I+1, s·reps]
            paths[(n, name)] = (pe, pt)
            inside = interpolate(J, eta_axis, tau_axis, pe, pt) >= threshold  # [I+1, trials]
            reached = inside.any(0)
            first = torch.where(reached, inside.double().argmax(0).double(), torch.full_like(reached, math.nan, dtype=dt))
            th = draw_theta(pe[-1].unsqueeze(-1), pt[-1].unsqueeze(-1), fep, generator(cfg.seed, f"final_theta_{n}_{name}"))
            j_final = toy_returns(th, cfg.horizon, cfg.gamma, seed=stream_seed(cfg.seed, f"final_env_{n}_{name}")).mean(-1)
            for i in range(s):
                sl = slice(i * reps, (i + 1) * reps)
                jf, rc, fi = j_final[sl], reached[sl], first[sl]
                detour = fi[rc] / min_steps[i]
                rows.append({
                    "N": n, "iterations": iters, "method": name, "eta0": cfg.starts[i], "tau0": cfg.tau0, "repeats": reps,
                    "final_eta_mean": pe[-1, sl].mean().item(), "final_tau_mean": pt[-1, sl].mean().item(),
                    "final_J_mean": jf.mean().item(), "final_J_se": (jf.std() / reps**0.5).item() if reps > 1 else 0.0,
                    "frac_final_in_vicinity": (jf >= threshold).double().mean().item(),
                    "frac_reached": rc.double().mean().item(),
                    "median_iters_to_reach": fi[rc].median().item() if bool(rc.any()) else math.nan,
                    "min_steps_to_reach": min_steps[i].item(),
                    "median_detour_ratio": detour.median().item() if bool(rc.any()) else math.nan,
                    "J_star": j_star, "threshold": threshold,
                })
    write_csv(f"{out}/fig4_3.csv", rows)
    # the grid itself, for anyone who wants to redraw the contour
    write_csv(f"{out}/fig4_3_grid.csv", [{"eta": E[a, b].item(), "tau": T[a, b].item(), "J": J[a, b].item()} for a in range(J.shape[0]) for b in range(J.shape[1])])

    import matplotlib.pyplot as plt

    fig, axes = experiment_figure(ncols=len(settings), nrows=len(cfg.methods), size=(4.4, 3.3))
    fig.set_layout_engine("constrained")  # room for the shared colour bar
    colors = ["tab:blue", "tab:green", "tab:red", "tab:purple", "tab:orange"]
    for r, name in enumerate(cfg.methods):
        for c, (n, iters) in enumerate(settings):
            ax = axes[r, c]
            cs = ax.contourf(E.numpy(), T.numpy(), J.numpy(), levels=14, cmap="Greys")
            ax.contour(E.numpy(), T.numpy(), J.numpy(), levels=[threshold], colors="gold", linewidths=1.0)
            pe, pt = paths[(n, name)]
            for i in range(s):
                col = colors[i % len(colors)]
                for q in range(1, reps):
                    ax.plot(pe[:, i * reps + q], pt[:, i * reps + q], color=col, lw=0.5, alpha=0.15)
                ax.plot(pe[:, i * reps], pt[:, i * reps], color=col, lw=1.4, label=f"η₁ = {cfg.starts[i]}")
                ax.plot(pe[-1, i * reps], pt[-1, i * reps], "o", color=col, ms=4)
            ax.plot(*rho_star, "*", color="gold", ms=10, mec="k", label="grid maximum")
            ax.set_xlim(eta_axis[0].item(), eta_axis[-1].item())
            ax.set_ylim(0.0, tau_axis[-1].item())
            ax.set_xlabel("η (mean)")
            ax.set_ylabel("τ (standard deviation)")
            ax.set_title(f"({'abcdefghij'[2 * r + c]}) {name}, N = {n}, {iters} iterations", fontsize=9)
            if r == 0 and c == 0:
                ax.legend(fontsize=6, loc="upper right")
    fig.colorbar(cs, ax=axes, shrink=0.5, label="J(η, τ)")
    fig.savefig(f"{out}/fig4_3.png", dpi=72)  # < 300 kB with the faint repeat paths
    plt.close(fig)

    headline: dict[str, Any] = {"J_star": j_star, "rho_star": list(rho_star), "threshold": threshold, "repeats": reps}
    for r in rows:
        key = f"{r['method']}_N{r['N']}_eta{r['eta0']}"
        headline[f"final_J_{key}"] = r["final_J_mean"]
        headline[f"frac_reached_{key}"] = r["frac_reached"]
        headline[f"detour_{key}"] = r["median_detour_ratio"]
    return headline
