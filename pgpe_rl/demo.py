"""A small demonstration of the estimator core (the README's first command until the training
system of issue 5 replaces it).

On a black-box quadratic R(θ) = −‖θ − θ*‖² + noise in d = 12 dimensions (the number of
mountain-car features) it runs PGPE, PGPE-OB and IW-PGPE-OB (all records reused) with the
thesis' step rule ε = c/‖∇ρĴ‖, 20 independent trials batched as tensors, N = 10 episodes per
iteration, and writes TensorBoard scalars, a CSV and a learning-curve PNG.

    pgpe-demo --out outputs/demo
"""

from __future__ import annotations

import argparse
import csv
import os

import torch
from tensordict import TensorDict
from tqdm import tqdm

from pgpe_rl.distributions import GaussianHyperPolicy
from pgpe_rl.objectives import PGPELoss
from pgpe_rl.optim import NormalizedGradientAscent

METHODS = {
    "PGPE": dict(baseline="none"),
    "PGPE-OB": dict(baseline="optimal"),
    "IW-PGPE-OB": dict(baseline="optimal", weighting="importance"),
}


def run(out: str, iterations: int = 60, trials: int = 20, n: int = 10, d: int = 12, seed: int = 0) -> dict[str, torch.Tensor]:
    """Run the demo; returns the expected return J(ρ) per method, ``[iterations + 1, trials]``."""
    from torchrl.record.loggers import get_logger

    os.makedirs(out, exist_ok=True)
    gen = torch.Generator().manual_seed(seed)
    theta_star = torch.randn(d, generator=gen)
    eta0 = torch.randn(trials, d, generator=gen)
    logger = get_logger("tensorboard", logger_name=out, experiment_name="tb")
    curves: dict[str, torch.Tensor] = {}
    try:
        for name, kwargs in METHODS.items():
            run_gen = torch.Generator().manual_seed(seed + 1)
            hp = GaussianHyperPolicy(eta0.clone(), 1.0)
            loss = PGPELoss(hp, **kwargs)
            opt = NormalizedGradientAscent([hp.eta, hp.tau], lr=0.3, trial_dims=1)
            store: list[TensorDict] = []

            def expected_return() -> torch.Tensor:
                return -((hp.eta - theta_star).square() + hp.tau.square()).sum(-1).detach()

            js = [expected_return()]
            for it in tqdm(range(iterations), desc=name, leave=False):
                theta = hp.sample(n, run_gen)
                ret = -(theta - theta_star).square().sum(-1) + 0.5 * torch.randn(trials, n, generator=run_gen)
                store.append(TensorDict({"theta": theta, "return": ret, "sample_log_prob": hp.log_prob(theta).detach(),
                                         "iteration": torch.full((trials, n), it)}, batch_size=[trials, n]))
                records = torch.cat(store, -1) if kwargs.get("weighting") else store[-1]
                opt.zero_grad()
                diag = loss(records)
                diag["loss_pgpe"].backward()
                opt.step()
                hp.clamp_tau_()
                js.append(expected_return())
                logger.log_scalar(f"eval/{name}/expected_return", js[-1].mean().item(), step=it + 1)
                logger.log_scalar(f"diag/{name}/ess", diag["ess"].mean().item(), step=it + 1)
            curves[name] = torch.stack(js)
    finally:
        logger.experiment.close()
    _write(out, curves)
    return curves


def _write(out: str, curves: dict[str, torch.Tensor]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(os.path.join(out, "demo.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", *[f"{m}_{s}" for m in curves for s in ("mean", "se")]])
        its = next(iter(curves.values())).shape[0]
        for i in range(its):
            row = [i]
            for c in curves.values():
                row += [c[i].mean().item(), (c[i].std() / c.shape[1] ** 0.5).item()]
            w.writerow(row)
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, c in curves.items():
        mean, se = c.mean(1), c.std(1) / c.shape[1] ** 0.5
        x = torch.arange(c.shape[0]) * 10
        ax.plot(x, mean, label=name)
        ax.fill_between(x, mean - se, mean + se, alpha=0.25)
    ax.set_xlabel("episodes")
    ax.set_ylabel("expected return J(ρ)")
    ax.set_title("Quadratic black box, d = 12, N = 10 (mean ± se over trials)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(out, "demo.png"), dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="outputs/demo")
    p.add_argument("--iterations", type=int, default=60)
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    curves = run(a.out, a.iterations, a.trials, seed=a.seed)
    for name, c in curves.items():
        print(f"{name:12s} J: first {c[0].mean():9.3f}  last {c[-1].mean():9.3f}")
    print(f"wrote {a.out}/demo.png, {a.out}/demo.csv and TensorBoard logs in {a.out}/tb "
          f"(tensorboard --logdir {a.out})")


if __name__ == "__main__":
    main()
