"""Fig. 3.4 (§3.4.1, "Performance of Learned Policies"): the return after 50 policy-update
iterations against the number of episodes per iteration N, toy task, T = 20, 20 runs, for a good
(μ₀ = η₀ ~ U[−1.6, −0.1]) and a poor (U[−3, −0.1]) range of initial policies, σ₀ = τ₀ = 1.

Open readings, resolved: the return of a run is the expected return J of its final policy
(θ ~ p(θ|ρ) for PGPE, the Gaussian policy for REINFORCE), computed exactly
(:mod:`pgpe_rl.experiments.toy_exact`) instead of over test episodes — the same quantity without
evaluation noise; the N grid is ours; every method starts a run from the same μ₀; step
ε = 0.1/‖∇Ĵ‖, σ/τ floor 0.05, γ = 0.9, ξ = 0.1 with b(1) = 0. With N = 1 the plug-in optimal
baselines equal the one return (b* = R₁), so PGPE-OB and REINFORCE-OB estimate a zero gradient
and never move: their N = 1 points are the initial policies' returns.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from omegaconf import DictConfig

from pgpe_rl.experiments.ch3_toy import DTYPE, METHODS, one_thread, stream_seed, train_toy
from pgpe_rl.experiments.common import experiment_figure, save_figure, write_csv
from pgpe_rl.experiments.toy_exact import toy_gaussian_expected_return, toy_pgpe_expected_return

__all__ = ["Fig34Config", "run"]


@dataclass
class Fig34Config:
    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    runs: int = 20
    episodes: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5, 7, 10, 15, 20])  # the N axis
    horizon: int = 20
    gamma: float = 0.9
    iterations: int = 50
    inits: list[list[float]] = field(default_factory=lambda: [[-1.6, -0.1], [-3.0, -0.1]])  # (a), (b)
    std0: float = 1.0
    lr: float = 0.1
    step_rule: str = "normalized"  # normalized: ε = lr/‖∇Ĵ‖ (the thesis, §4.3.1) | fixed: ε = lr
    xi: float = 0.1
    methods: list[str] = field(default_factory=lambda: ["REINFORCE", "REINFORCE-OB", "PGPE", "PGPE-MB", "PGPE-OB"])


#: The sizes ``quick=true`` replaces by the smoke version's (set with it, they would not be used).
QUICK_FIXES = ('runs', 'iterations', 'episodes')

def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    with one_thread():  # small tensors on a shared 2-core machine: one thread is far faster
        return _run(cfg, out)


def _run(cfg: DictConfig, out: str) -> dict[str, Any]:
    runs, iters, ns = (3, 3, [1, 2]) if cfg.quick else (cfg.runs, cfg.iterations, list(cfg.episodes))
    g = torch.Generator().manual_seed(stream_seed(cfg.seed, "init"))
    u = torch.rand(len(cfg.inits), runs, generator=g, dtype=DTYPE)
    lo = torch.tensor([r[0] for r in cfg.inits], dtype=DTYPE)[:, None]
    hi = torch.tensor([r[1] for r in cfg.inits], dtype=DTYPE)[:, None]
    mean0 = lo + (hi - lo) * u  # [inits, runs], the same for every method and N
    rows, final = [], {}
    for name in cfg.methods:
        m = METHODS[name]
        for n in ns:
            res = train_toy(m, mean0, cfg.std0, iterations=iters, episodes=n, horizon=cfg.horizon, gamma=cfg.gamma,
                            lr=cfg.lr, seed=stream_seed(cfg.seed, f"{name}:{n}"), xi=cfg.xi, step_rule=cfg.step_rule)
            exact = toy_pgpe_expected_return if m.family == "pgpe" else toy_gaussian_expected_return
            j = exact(res.mean[-1], res.std[-1], cfg.horizon, cfg.gamma)  # [inits, runs]
            final[(name, n)] = j
            for i, rng in enumerate(cfg.inits):
                rows.append({"method": name, "init_low": rng[0], "init_high": rng[1], "N": n,
                             "return_mean": j[i].mean().item(), "return_se": (j[i].std() / runs**0.5).item()})
    write_csv(f"{out}/fig3_4.csv", rows)

    headline: dict[str, Any] = {}
    for i, rng in enumerate(cfg.inits):
        tag = f"init[{rng[0]},{rng[1]}]"
        best = []
        for n in ns:
            means = {name: final[(name, n)][i].mean().item() for name in cfg.methods}
            best.append(max(means, key=means.get))
        headline[f"{tag}_best_method_per_N"] = dict(zip(map(str, ns), best))
        for name in cfg.methods:
            headline[f"{tag}_{name}_mean_return_over_N"] = sum(final[(name, n)][i].mean().item() for n in ns) / len(ns)

    fig, axes = experiment_figure(ncols=len(cfg.inits), size=(5.0, 3.8))
    for i, (ax, rng) in enumerate(zip(axes[0], cfg.inits)):
        for k, name in enumerate(cfg.methods):
            jit = [n * (1 + 0.015 * (k - len(cfg.methods) / 2)) for n in ns]  # keep the error bars apart
            ax.errorbar(jit, [final[(name, n)][i].mean().item() for n in ns],
                        yerr=[(final[(name, n)][i].std() / runs**0.5).item() for n in ns],
                        marker="o", ms=3, capsize=2, ls="--" if name.startswith("REINFORCE") else "-", label=name)
        ax.set_xscale("log")
        ax.set_xticks(ns, [str(n) for n in ns])
        ax.set_xlabel("episodes per iteration N")
        ax.set_ylabel(f"expected return after {iters} iterations")
        label = "(a) good" if i == 0 else "(b) poor"
        ax.set_title(f"Fig. 3.4{label} init: μ₀ ~ U[{rng[0]}, {rng[1]}], {runs} runs (± se)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    save_figure(fig, f"{out}/fig3_4.png")
    return headline
