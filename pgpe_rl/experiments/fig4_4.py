"""Figure 4.4 (§4.3.1): directions of gradients estimated from off-policy samples, against the
true gradient, for NIW-PGPE, IW-PGPE and IW-PGPE-OB.

At ρ = (−0.8, 0.5), N′ = 10 samples drawn from ρ′ = (−1.6, 1) (T = 10, γ = 0.9) are reused by
each method; this is repeated with 20 seeds. The true gradient is plain PGPE (Eq. 2.4) from
10 000 on-policy samples at ρ. Panels (a, c, e): the estimated directions (unit vectors) and the
true one; (b, d, f): histograms of the angle between them.

Choices the thesis leaves open (also in docs/reproduction/fig4_4.md):

* The angle is signed, in degrees in (−180, 180]: from the true gradient to the estimate,
  positive counter-clockwise with η on the horizontal and τ on the vertical axis (the axes of
  Fig. 4.3); :func:`~pgpe_rl.experiments.toy_reuse.signed_angle_deg`. The thesis does not say
  which way it measures; ``angle_flipped`` (the other orientation) is written too.
* Each method uses only the N′ off-policy samples ("we then reuse these off-policy samples").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from omegaconf import DictConfig

from pgpe_rl.estimators import hyper_log_prob
from pgpe_rl.experiments.common import experiment_figure, save_figure, toy_returns, write_csv
from pgpe_rl.experiments.toy_reuse import (
    METHOD_STYLE,
    TOY_METHODS,
    draw_theta,
    generator,
    method_gradient,
    signed_angle_deg,
    stream_seed,
    true_gradient,
)

__all__ = ["Fig44Config", "run"]


@dataclass
class Fig44Config:
    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    target: list[float] = field(default_factory=lambda: [-0.8, 0.5])  # ρ = (η, τ)
    sampler: list[float] = field(default_factory=lambda: [-1.6, 1.0])  # ρ′
    n_samples: int = 10  # N′
    seeds: int = 20
    true_samples: int = 10_000
    horizon: int = 10
    gamma: float = 0.9
    methods: list[str] = field(default_factory=lambda: ["NIW-PGPE", "IW-PGPE", "IW-PGPE-OB"])
    bins: int = 12  # histogram bins over [−180, 180]


#: The sizes ``quick=true`` replaces by the smoke version's (set with it, they would not be used).
QUICK_FIXES = ('seeds', 'true_samples')

def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    seeds, n_true = (20, 1000) if cfg.quick else (cfg.seeds, cfg.true_samples)
    dt = torch.float64
    eta, tau = torch.full((seeds, 1), cfg.target[0], dtype=dt), torch.full((seeds, 1), cfg.target[1], dtype=dt)
    eta_p, tau_p = torch.full_like(eta, cfg.sampler[0]), torch.full_like(tau, cfg.sampler[1])
    theta = draw_theta(eta_p, tau_p, cfg.n_samples, generator(cfg.seed, "offpolicy_theta"))  # [seeds, N′, 1]
    returns = toy_returns(theta, cfg.horizon, cfg.gamma, seed=stream_seed(cfg.seed, "offpolicy_env"))
    log_q = hyper_log_prob(theta, eta_p, tau_p)
    ref, _ = true_gradient(eta[:1], tau[:1], n_true, cfg.horizon, cfg.gamma, stream_seed(cfg.seed, "true"))
    ref_b = type(ref)(ref.eta.expand_as(eta), ref.tau.expand_as(tau))

    rows, angles, dirs = [], {}, {}
    for name in cfg.methods:
        # every sample is off-policy, so n_new = N′: the reuse methods use all of them
        g, _ = method_gradient(TOY_METHODS[name], theta, returns, log_q, eta, tau, cfg.n_samples)
        a = signed_angle_deg(g, ref_b)  # signed: from the true gradient to g, counter-clockwise > 0
        angles[name] = a
        norm = g.norm().clamp_min(torch.finfo(dt).tiny)
        dirs[name] = (g.eta[:, 0] / norm, g.tau[:, 0] / norm)
        for k in range(seeds):
            flipped = -a[k].item() if abs(a[k].item()) < 180.0 else 180.0
            rows.append({
                "method": name, "seed": k, "grad_eta": g.eta[k, 0].item(), "grad_tau": g.tau[k, 0].item(),
                "true_grad_eta": ref.eta.item(), "true_grad_tau": ref.tau.item(), "angle": a[k].item(), "angle_flipped": flipped,
            })
    write_csv(f"{out}/fig4_4.csv", rows)

    fig, axes = experiment_figure(ncols=2, nrows=len(cfg.methods), size=(4.2, 3.2))
    rn = ref.norm().item()
    edges = torch.linspace(-180, 180, cfg.bins + 1).tolist()
    for r, name in enumerate(cfg.methods):
        ax, hx = axes[r, 0], axes[r, 1]
        color = METHOD_STYLE[name][0]
        de, dtau = dirs[name]
        for k in range(seeds):
            ax.plot([0, de[k].item()], [0, dtau[k].item()], color="tab:blue", lw=0.8, alpha=0.7, label="estimated (unit)" if k == 0 else None)
        ax.plot([0, ref.eta.item() / rn], [0, ref.tau.item() / rn], color="tab:red", lw=2.2, label="true (unit)")
        ax.set_xlim(-1.1, 1.1)
        ax.set_ylim(-1.1, 1.1)
        ax.set_aspect("equal")
        ax.set_xlabel("∇η direction")
        ax.set_ylabel("∇τ direction")
        ax.set_title(f"({'acegik'[r]}) {name}: directions, {seeds} seeds", fontsize=9)
        ax.legend(fontsize=6, loc="lower left")
        hx.hist(angles[name].tolist(), bins=edges, color=color, edgecolor="k")
        hx.set_xlim(-180, 180)
        hx.set_xticks(range(-180, 181, 60))
        hx.set_xlabel("angle from the true gradient (°, counter-clockwise > 0)", fontsize=8)
        hx.set_ylabel("count")
        hx.set_title(f"({'bdfhjl'[r]}) {name}: angles", fontsize=9)
    save_figure(fig, f"{out}/fig4_4.png")

    headline: dict[str, Any] = {"true_grad": [ref.eta.item(), ref.tau.item()], "seeds": seeds}
    for name, a in angles.items():
        headline[f"angle_mean_{name}"] = a.mean().item()
        headline[f"angle_min_{name}"], headline[f"angle_max_{name}"] = a.min().item(), a.max().item()
        headline[f"frac_in_-150_-90_{name}"] = ((a >= -150) & (a <= -90)).double().mean().item()
        headline[f"frac_in_90_150_{name}"] = ((a >= 90) & (a <= 150)).double().mean().item()
        headline[f"frac_in_-60_60_{name}"] = (a.abs() <= 60).double().mean().item()
    return headline
