"""Diagnostics behind docs/reproduction/fig4_7.md: why each claim of Fig 4.7 holds or not.

    python scripts/fig4_7_diagnostics.py analyse RUN_DIR   # RUN_DIR: the output of recipes/fig4_7.py
    python scripts/fig4_7_diagnostics.py variants OUT_DIR  # extra training runs (a few minutes each)

``analyse`` reads the recipe's per-method checkpoints (iteration 0 and the last) and prints, per
method, how many of the trials ever changed their parameters (a REINFORCE-family trial whose
episodes all have the floor return gets an exactly zero gradient and never moves), the final
spread parameter (τ or σ), and the final return of each trial.

``variants`` trains, on the recipe's setup (10 trials, 100 iterations), the runs that test the
explanations: the τ and ESS traces of IW-PGPE and IW-PGPE-OB; IW-PGPE with every reward shifted by
+1 (rewards 0/2 instead of −1/+1, so the floor return is 0: a what-if that isolates the
estimator's sensitivity to the offset of the returns, not a setting of the experiment); R³ with
flattened weights (ν = 0.5) and with the exponential reward transform; RWR without reuse.
"""

from __future__ import annotations

import csv
import glob
import os
import sys
import time

import torch

from pgpe_rl.experiments.common import compose_train_config
from pgpe_rl.train import train

FLOOR = -17.4297  # −Σₜ γ^(t−1), T = 40, γ = 0.95: no step at the goal


def _ckpts(run):
    files = sorted(glob.glob(os.path.join(run, "checkpoints", "ckpt_*.pt")))
    return torch.load(files[0], weights_only=True), torch.load(files[-1], weights_only=True)


def analyse(run_dir: str) -> None:
    """Per method: trials that moved, final τ/σ, final return per trial; then the paired
    differences (same initial draws per trial) of the mean return over all evaluations."""
    print("| method | trials that moved | final τ or σ (mean over trials) | final expected return per trial |")
    print("|---|---|---|---|")
    curves: dict[str, torch.Tensor] = {}
    for run in sorted(glob.glob(os.path.join(run_dir, "runs", "*"))):
        first, last = _ckpts(run)
        p0, p1 = first["loss"], last["loss"]
        keys = [k for k in p1 if k.endswith(("eta", "tau", "mu", "sigma"))]
        moved = torch.zeros(last["eval"]["expected"].shape[-1], dtype=torch.bool)
        for k in keys:
            moved |= (p0[k] != p1[k]).reshape(moved.shape[0], -1).any(-1)
        spread = next(p1[k] for k in keys if k.endswith(("tau", "sigma")))
        final = last["eval"]["expected"][-1]
        name = os.path.basename(run)
        curves[name] = last["eval"]["expected"].to(torch.float64)  # [E, M]
        print(f"| {name} | {int(moved.sum())}/{moved.numel()} | {spread.mean():.3f} | "
              f"{', '.join(f'{v:.2f}' for v in final.tolist())} |")
    pairs = [("iw_pgpe_ob", n) for n in curves if n != "iw_pgpe_ob"] + [("iw_reinforce_ob", "tiw_enac")]
    print("\n| A − B | mean return over evaluations, paired over trials (± se) | final return, paired (± se) |")
    print("|---|---|---|")
    for a, b in pairs:
        if a in curves and b in curves:
            d, e = curves[a].mean(0) - curves[b].mean(0), curves[a][-1] - curves[b][-1]
            se = lambda x: x.std() / x.numel() ** 0.5  # noqa: E731
            print(f"| {a} − {b} | {d.mean():+.3f} ± {se(d):.3f} | {e.mean():+.3f} ± {se(e):.3f} |")


VARIANTS = {
    "iw_pgpe": ["algo=iw_pgpe"],
    "iw_pgpe_reward_plus_1": ["algo=iw_pgpe"],  # with the monkeypatched reward, see below
    "iw_pgpe_ob": ["algo=iw_pgpe_ob"],
    "r3_flatten_0.5": ["algo=r3", "algo.iw_flatten=0.5"],
    "r3_exp": ["algo=r3", "algo.reward_transform=exp"],
    "rwr": ["algo=rwr"],
}


def _reward_plus_one():
    """Shift every mountain-car reward by +1 until the returned undo() is called."""
    from pgpe_rl.envs import MountainCarEnv

    original = MountainCarEnv._transition

    def shifted(self, state, action):
        nxt, r = original(self, state, action)
        return nxt, r + 1.0

    MountainCarEnv._transition = shifted

    def undo() -> None:
        MountainCarEnv._transition = original

    return undo


def variants(out_dir: str, names: list[str]) -> None:
    tags = ["eval/expected_return", "diag/tau_mean", "diag/ess", "diag/max_log_weight"]
    for name in names or list(VARIANTS):
        run = os.path.join(out_dir, name)
        cfg = compose_train_config(*VARIANTS[name], "trials=10", "iterations=100", "eval_every=10", "logger=none",
                                   "logger.csv=true", "checkpoint_every=100")
        undo = _reward_plus_one() if name.endswith("reward_plus_1") else (lambda: None)
        t0 = time.perf_counter()
        try:
            res = train(cfg, run_dir=run)
        finally:
            undo()
        wall = time.perf_counter() - t0
        by: dict[int, dict[str, float]] = {}
        with open(os.path.join(run, "scalars.csv")) as f:
            for r in csv.DictReader(f):
                by.setdefault(int(r["step"]), {})[r["tag"]] = float(r["value"])
        print(f"\n{name} ({wall:.0f} s): final expected return {res.expected_return[-1].mean():.2f} ± "
              f"{res.expected_return[-1].std() / 10 ** 0.5:.2f}")
        print("| iteration | " + " | ".join(tags) + " |")
        print("|---" * (len(tags) + 1) + "|")
        for step in (1, 10, 25, 50, 75, 100):
            print(f"| {step} | " + " | ".join(f"{by[step].get(t, float('nan')):.3g}" for t in tags) + " |")


if __name__ == "__main__":
    what, where = sys.argv[1], sys.argv[2]
    analyse(where) if what == "analyse" else variants(where, sys.argv[3:])
