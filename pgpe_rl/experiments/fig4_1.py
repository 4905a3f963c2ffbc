"""Figure 4.1 (§4.3.1, "Estimated Gradients"): variance and squared bias of the η-gradient of
six PGPE methods over 20 iterations of data reuse.

Protocol (the paragraph before Eq. 4.2): N = 10 episodes of T = 10 steps per iteration,
γ = 0.9, η₁ ~ N(0, 1), τ₁ = 1. At iteration L, M = 10 000 independent trials each hold their own
samples D^{1:L}_m, D^l_m ~ p(h, θ|ρ_l), and each method estimates ∇η J(ρ_L) from them; the
variance is over the M trials, the squared bias is against the "true" gradient, plain PGPE
(Eq. 2.4) from 10 000 on-policy samples. ρ is then moved along that estimated true gradient
(with the thesis' step 0.1/‖∇ρJ‖ and τ floor 0.05), so every trial and every method sees the
same ρ_1 … ρ_20.

Choices the thesis leaves open, each also in docs/reproduction/fig4_1.md:

* ρ moves along the whole estimated true gradient ∇ρJ = (∇η, ∇τ) (the text names ∇η J only,
  but the update is of ρ = (η, τ) and every other experiment updates both);
  ``update_blocks=eta`` gives the literal reading (only η moves, τ stays 1).
* η₁ is one draw from N(0, 1) (stream "eta0" of the seed): one run, as in the figure.
* The bias reference is the thesis' (10 000 on-policy samples, no baseline); its own Monte
  Carlo noise, Var/M + Var_ref/10 000, is written next to every squared bias
  (``bias2_floor_eta``): a measured Bias² near that floor is zero within noise.
* The OB methods' baseline is the thesis' plug-in estimate (same samples as the gradient); the
  unbiased leave-one-out variant is measured on the same samples as well (``*_loo`` columns).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from omegaconf import DictConfig

from pgpe_rl.estimators import adaptive_step, hyper_log_prob
from pgpe_rl.experiments.common import experiment_figure, save_figure, toy_returns, write_csv
from pgpe_rl.experiments.toy_reuse import (
    METHOD_STYLE,
    TOY_METHODS,
    draw_theta,
    generator,
    method_gradient,
    stream_seed,
    true_gradient,
)

__all__ = ["Fig41Config", "run"]


@dataclass
class Fig41Config:
    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    trials: int = 10_000  # M
    n_samples: int = 10  # N per iteration
    horizon: int = 10
    gamma: float = 0.9
    iterations: int = 20
    true_samples: int = 10_000
    step: float = 0.1  # c of ε = c/‖∇ρJ‖
    tau_floor: float = 0.05
    tau0: float = 1.0
    eta0: Optional[float] = None  # None: one draw from N(0, 1)
    # which blocks of the true gradient move ρ: "rho" (η and τ, our reading) or "eta" (the
    # literal ∇η J of the text; τ stays at tau0)
    update_blocks: str = "rho"
    methods: list[str] = field(default_factory=lambda: list(TOY_METHODS))


def _stats(g: torch.Tensor, ref: torch.Tensor, ref_var: torch.Tensor) -> tuple[float, float, float, float]:
    """(Var, Bias², SE of Var, noise floor of Bias²) of estimates ``g`` ``[M, d]`` against ``ref`` ``[d]``."""
    m = g.shape[0]
    mean = g.mean(0)
    sq = (g - mean).square().sum(-1)
    var = sq.mean()
    return (
        var.item(),
        (mean - ref).square().sum().item(),
        (sq.std() / m**0.5).item(),
        (var / m + ref_var.sum()).item(),
    )


#: The sizes ``quick=true`` replaces by the smoke version's (set with it, they would not be used).
QUICK_FIXES = ('trials', 'iterations', 'true_samples')

def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    m, iters, n_true = (200, 4, 1000) if cfg.quick else (cfg.trials, cfg.iterations, cfg.true_samples)
    n, dt = cfg.n_samples, torch.float64
    if cfg.update_blocks not in ("rho", "eta"):
        raise ValueError(f"update_blocks must be 'rho' or 'eta'; got {cfg.update_blocks!r}")
    # η₁ ~ N(0, 1): one draw, shared by all trials (one run, as in the figure)
    eta0 = torch.randn(1, 1, generator=generator(cfg.seed, "eta0"), dtype=dt) if cfg.eta0 is None else torch.full((1, 1), cfg.eta0, dtype=dt)
    eta, tau = eta0, torch.full((1, 1), cfg.tau0, dtype=dt)
    methods = [TOY_METHODS[k] for k in cfg.methods]
    # every trial's samples D^{1:L}_m, preallocated for all iterations (views, no re-copying)
    theta_all = torch.empty(m, iters * n, 1, dtype=dt)
    ret_all = torch.empty(m, iters * n, dtype=dt)
    logq_all = torch.empty(m, iters * n, dtype=dt)
    rows = []
    for it in range(iters):
        # bias reference: the thesis' plain PGPE from fresh on-policy samples; ref_var is its noise
        ref, ref_var = true_gradient(eta, tau, n_true, cfg.horizon, cfg.gamma, stream_seed(cfg.seed, "true", it))
        e_m, t_m = eta.expand(m, 1), tau.expand(m, 1)
        th = draw_theta(e_m, t_m, n, generator(cfg.seed, "theta", it))
        new = slice(it * n, (it + 1) * n)
        theta_all[:, new] = th
        ret_all[:, new] = toy_returns(th, cfg.horizon, cfg.gamma, seed=stream_seed(cfg.seed, "env", it))
        logq_all[:, new] = hyper_log_prob(th, e_m, t_m)
        used = slice(0, (it + 1) * n)
        theta, returns, log_q = theta_all[:, used], ret_all[:, used], logq_all[:, used]
        for meth in methods:
            g, log_w = method_gradient(meth, theta, returns, log_q, e_m, t_m, n)
            var_e, b2_e, var_se, floor_e = _stats(g.eta, ref.eta[0], ref_var.eta[0])
            var_t, b2_t, _, _ = _stats(g.tau, ref.tau[0], ref_var.tau[0])
            row = {
                "iteration": it + 1, "method": meth.name, "eta": eta.item(), "tau": tau.item(),
                "true_grad_eta": ref.eta.item(), "true_grad_tau": ref.tau.item(),
                "var_eta": var_e, "var_eta_se": var_se, "bias2_eta": b2_e, "bias2_floor_eta": floor_e,
                "var_tau": var_t, "bias2_tau": b2_t,
                "var_eta_loo": float("nan"), "bias2_eta_loo": float("nan"), "bias2_floor_eta_loo": float("nan"),
                "mean_max_weight": float("nan") if log_w is None else log_w.amax(-1).exp().mean().item(),
            }
            if meth.baseline:
                g_loo, _ = method_gradient(meth, theta, returns, log_q, e_m, t_m, n, leave_one_out=True)
                row["var_eta_loo"], row["bias2_eta_loo"], _, row["bias2_floor_eta_loo"] = _stats(g_loo.eta, ref.eta[0], ref_var.eta[0])
            rows.append(row)
        step_tau = ref.tau if cfg.update_blocks == "rho" else torch.zeros_like(ref.tau)
        eta, tau, _ = adaptive_step(eta, tau, ref.eta, step_tau, cfg.step, cfg.tau_floor)
    write_csv(f"{out}/fig4_1.csv", rows)

    fig, axes = experiment_figure(ncols=2, size=(5.6, 4.0))
    for meth in methods:
        rs = [r for r in rows if r["method"] == meth.name]
        x = [r["iteration"] for r in rs]
        color, ls = METHOD_STYLE[meth.name]
        axes[0, 0].errorbar(x, [r["var_eta"] for r in rs], yerr=[r["var_eta_se"] for r in rs], color=color, ls=ls, label=meth.name, capsize=2)
        axes[0, 1].plot(x, [r["bias2_eta"] for r in rs], color=color, ls=ls, marker=".", label=meth.name)
    floor = [r["bias2_floor_eta"] for r in rows if r["method"] == "PGPE"] if "PGPE" in cfg.methods else None
    if floor:
        axes[0, 1].plot(range(1, iters + 1), floor, color="k", lw=0.8, ls=":", label="MC noise floor (PGPE)")
    for ax, name in ((axes[0, 0], "Variance"), (axes[0, 1], "Bias²")):
        ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel(f"{name} of ∇η Ĵ")
        ax.grid(alpha=0.3)
    axes[0, 0].set_title(f"(a) Variance over M = {m} trials (± se)")
    axes[0, 1].set_title(f"(b) Bias² vs PGPE with {n_true} on-policy samples")
    axes[0, 0].legend(fontsize=7)
    axes[0, 1].legend(fontsize=7)
    save_figure(fig, f"{out}/fig4_1.png")

    def mean_over_iters(method: str, key: str) -> float:
        v = [r[key] for r in rows if r["method"] == method]
        return sum(v) / len(v)

    headline: dict[str, Any] = {"eta0": eta0.item(), "trials": m, "iterations": iters}
    for meth in methods:
        for key in ("var_eta", "bias2_eta", "bias2_floor_eta", "var_eta_loo", "bias2_eta_loo"):
            headline[f"{key}_mean_{meth.name}"] = mean_over_iters(meth.name, key)
        # measured Bias² over its noise floor, averaged over iterations: about 1 (± ~0.3 for 20
        # iterations) when the estimator is unbiased, since E[measured] = Bias² + floor
        rs = [r for r in rows if r["method"] == meth.name]
        headline[f"bias2_over_floor_{meth.name}"] = sum(r["bias2_eta"] / r["bias2_floor_eta"] for r in rs) / len(rs)
        if meth.baseline:
            headline[f"bias2_loo_over_floor_{meth.name}"] = sum(r["bias2_eta_loo"] / r["bias2_floor_eta_loo"] for r in rs) / len(rs)
    lowest = [min((r for r in rows if r["iteration"] == i), key=lambda r: r["var_eta"])["method"] for i in range(1, iters + 1)]
    headline["lowest_variance_by_iteration"] = lowest
    return headline
