"""Table 3.1 (§3.4.1, "Variance and Bias", "Symmetric Sampling for PGPE"): variance and bias of
the gradient estimates of the seven methods on the toy task at one fixed policy.

μ = η = −1.5, σ = τ = 1, γ = 0.9, T ∈ {10, 50}, N = 100 episodes per estimate (the SyS methods:
50 symmetric pairs, §3.4.1), 100 independent runs. REINFORCE's gradient is with respect to the
Gaussian policy's (μ, σ), PGPE's with respect to the hyper-parameters (η, τ).

Readings the thesis leaves open, resolved here (and in ``docs/reproduction/table3_1.md``):

* "variance" of a block is the trace of the covariance of its estimate over the runs (Eq. 3.1;
  one coordinate here), with the unbiased (n − 1) normalisation;
* the bias reference: the thesis "regard[s] gradients estimated with N = 1000 as true gradients".
  The toy task's true gradients have a closed form (:mod:`pgpe_rl.experiments.toy_exact`), so
  ``bias_*`` is |mean over runs − true gradient|; the literal reading (each method's own N = 1000
  estimate, averaged over the runs) is also computed and written to the JSON as ``bias_*_n1000``;
* the moving-average state of PGPE-MB at a fixed ρ: the state a run carries into an iteration at
  this ρ (100 earlier updates, see :func:`~pgpe_rl.experiments.ch3_toy.fixed_rho_gradients`);
  the variance with b(1) = 0 (a run's first iteration) is in the JSON as ``*_cold``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from omegaconf import DictConfig

from pgpe_rl.experiments.ch3_toy import DTYPE, METHODS, fixed_rho_gradients, one_thread, stream_seed
from pgpe_rl.experiments.common import experiment_figure, save_figure, write_csv
from pgpe_rl.experiments.toy_exact import toy_pgpe_true_gradient, toy_reinforce_true_gradient

__all__ = ["Table31Config", "run"]


@dataclass
class Table31Config:
    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    runs: int = 100
    episodes: int = 100  # N per estimate (SyS: N/2 pairs)
    reference_episodes: int = 1000  # the thesis' "N = 1000" reference (literal reading, JSON)
    horizons: list[int] = field(default_factory=lambda: [10, 50])
    gamma: float = 0.9
    mean: float = -1.5  # μ = η
    std: float = 1.0  # σ = τ
    xi: float = 0.1  # ξ of the moving average (the thesis gives none)
    mb_warmup: int = 100  # baseline updates before the measured batch (0: b(1) = 0)
    methods: list[str] = field(default_factory=lambda: list(METHODS))


def _true_gradient(family: str, mean: float, std: float, horizon: int, gamma: float) -> tuple[float, float]:
    if family == "reinforce":
        g = toy_reinforce_true_gradient(torch.full((1, 1), mean, dtype=DTYPE)[..., None], torch.full((1,), std, dtype=DTYPE)[..., None], horizon, gamma)
        return g.mu.item(), g.sigma.item()
    g = toy_pgpe_true_gradient(torch.full((1,), mean, dtype=DTYPE)[..., None], torch.full((1,), std, dtype=DTYPE)[..., None], horizon, gamma)
    return g.eta.item(), g.tau.item()


#: The sizes ``quick=true`` replaces by the smoke version's (set with it, they would not be used).
QUICK_FIXES = ('runs', 'episodes', 'reference_episodes')

def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    with one_thread():  # small tensors on a shared 2-core machine: one thread is far faster
        return _run(cfg, out)


def _run(cfg: DictConfig, out: str) -> dict[str, Any]:
    runs, n, n_ref = (20, 20, 100) if cfg.quick else (cfg.runs, cfg.episodes, cfg.reference_episodes)
    rows, extra = [], {}
    for horizon in cfg.horizons:
        for name in cfg.methods:
            m = METHODS[name]
            kw = dict(runs=runs, horizon=horizon, gammas=[cfg.gamma], xi=cfg.xi, mb_warmup=cfg.mb_warmup)
            g = fixed_rho_gradients(m, cfg.mean, cfg.std, episodes=n, seed=cfg.seed, **kw)
            g_ref = fixed_rho_gradients(m, cfg.mean, cfg.std, episodes=n_ref, seed=stream_seed(cfg.seed, "reference"), **kw)
            truth = _true_gradient(m.family, cfg.mean, cfg.std, horizon, cfg.gamma)
            row: dict[str, Any] = {"method": name, "T": horizon, "var_eta": 0.0, "var_tau": 0.0, "bias_eta": 0.0, "bias_tau": 0.0}
            info: dict[str, float] = {}
            for b, est, ref, true in zip(("eta", "tau"), g, g_ref, truth):
                est, ref = est[0], ref[0]  # [runs] at the one γ
                var = est.var().item()  # trace of the block's covariance (d = 1)
                row[f"var_{b}"] = var
                row[f"bias_{b}"] = abs(est.mean().item() - true)
                info[f"bias_{b}_se"] = math.sqrt(var / runs)
                info[f"bias_{b}_n1000"] = abs(est.mean().item() - ref.mean().item())
                info[f"true_grad_{b}"] = true
                info[f"mean_{b}"] = est.mean().item()
            if m.baseline == "moving":
                cold = fixed_rho_gradients(m, cfg.mean, cfg.std, episodes=n, seed=cfg.seed, **{**kw, "mb_warmup": 0})
                info["var_eta_cold"], info["var_tau_cold"] = cold[0][0].var().item(), cold[1][0].var().item()
            rows.append(row)
            extra[f"{name}@T={horizon}"] = info
    write_csv(f"{out}/table3_1.csv", rows)
    headline = _claims(rows, cfg.horizons)
    _plot(rows, extra, cfg, runs, n, f"{out}/table3_1.png")
    headline["details"] = extra
    return headline


def _claims(rows: list[dict[str, Any]], horizons: list[int]) -> dict[str, Any]:
    """The orderings of ../shared/EXPERIMENTS.md's T3.1 claim, per T (True where they hold)."""
    v = {(r["method"], r["T"]): r for r in rows}
    out: dict[str, Any] = {}
    have = {r["method"] for r in rows}
    for t in horizons:
        def var(name, b):
            return v[(name, t)][f"var_{b}"]
        if {"REINFORCE", "PGPE"} <= have:
            out[f"T{t}_var_ratio_REINFORCE_over_PGPE_eta"] = var("REINFORCE", "eta") / var("PGPE", "eta")
        if {"PGPE", "PGPE-MB", "PGPE-OB"} <= have:
            for b in ("eta", "tau"):
                out[f"T{t}_OB<MB<PGPE_{b}"] = var("PGPE-OB", b) < var("PGPE-MB", b) < var("PGPE", b)
        if {"PGPE-OB", "REINFORCE-OB"} <= have:
            out[f"T{t}_PGPE-OB<REINFORCE-OB_eta"] = var("PGPE-OB", "eta") < var("REINFORCE-OB", "eta")
        if {"PGPE-MB", "PGPE-MB-SyS"} <= have:
            out[f"T{t}_SyS_lowers_MB_eta"] = var("PGPE-MB-SyS", "eta") < var("PGPE-MB", "eta")
        if {"PGPE-OB", "PGPE-OB-SyS"} <= have:
            out[f"T{t}_SyS_raises_OB_eta"] = var("PGPE-OB-SyS", "eta") > var("PGPE-OB", "eta")
    if len(horizons) == 2 and {"REINFORCE", "PGPE"} <= have:
        t0, t1 = horizons
        for name in ("REINFORCE", "REINFORCE-OB", "PGPE", "PGPE-OB"):
            if name in have:
                out[f"growth_T{t1}/T{t0}_{name}_eta"] = v[(name, t1)]["var_eta"] / v[(name, t0)]["var_eta"]
    return out


def _plot(rows, extra, cfg, runs: int, n: int, path: str) -> None:
    fig, axes = experiment_figure(ncols=2, nrows=2, size=(6.0, 3.4))
    names = list(dict.fromkeys(r["method"] for r in rows))
    x = torch.arange(len(names), dtype=torch.float64)
    width = 0.8 / len(cfg.horizons)
    for j, (b, label) in enumerate((("eta", "mean parameter (μ or η)"), ("tau", "deviation parameter (σ or τ)"))):
        for k, t in enumerate(cfg.horizons):
            sel = {r["method"]: r for r in rows if r["T"] == t}
            xs = (x + (k - (len(cfg.horizons) - 1) / 2) * width).tolist()
            axes[0, j].bar(xs, [sel[m][f"var_{b}"] for m in names], width, label=f"T = {t}")
            axes[1, j].bar(xs, [sel[m][f"bias_{b}"] for m in names], width, label=f"T = {t}",
                           yerr=[extra[f"{m}@T={t}"][f"bias_{b}_se"] for m in names], capsize=2)
        axes[0, j].set_yscale("log")
        axes[1, j].set_yscale("log", nonpositive="clip")
        axes[0, j].set_ylabel("variance over runs")
        axes[0, j].set_title(f"Table 3.1, variance, {label}", fontsize=9)
        axes[1, j].set_ylabel("|mean − true gradient| (± se)")
        axes[1, j].set_title(f"Table 3.1, bias, {label}", fontsize=9)
        for i in range(2):
            axes[i, j].set_xticks(x.tolist(), names, rotation=30, ha="right", fontsize=8)
            axes[i, j].set_xlabel("method")
            axes[i, j].legend(fontsize=7)
    fig.suptitle(f"toy task, μ=η={cfg.mean}, σ=τ={cfg.std}, γ={cfg.gamma}, N={n}, {runs} runs", fontsize=9)
    save_figure(fig, path)
