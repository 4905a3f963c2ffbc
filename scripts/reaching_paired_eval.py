"""Paired evaluation of the final hyper-parameters of a reaching recipe's PGPE-family runs.

    python scripts/reaching_paired_eval.py OUT/runs reach_9dof niw_pgpe_ob truncated_iw_pgpe_ob iw_pgpe_ob pgpe_ob

Reads ``OUT/runs/<method>/params.pt`` (the final η, τ ``[M, d]`` that the recipes keep) and
estimates each trial's expected return from ``--episodes`` fresh episodes θ = η + τ ε, with the
same standard-normal draws ε for every method (common random numbers; the env is
deterministic), then prints each method's mean ± se over trials and every pairwise difference,
paired by trial (trial m of every method starts from the same Θ₀). The recipes' own paired
differences (``paired_final_difference_*`` in ``<id>.json``) come from the train loop's last
evaluation instead; this script serves runs made before they were written, and a second opinion.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from pgpe_rl.collectors import collect_linear  # noqa: E402
from pgpe_rl.experiments.reaching import compose_train_config  # noqa: E402
from pgpe_rl.train import build_env, build_features  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path, help="a recipe's runs/ folder")
    parser.add_argument("env", help="the env config, e.g. reach_9dof")
    parser.add_argument("methods", nargs="+", help="configs/algo names of PGPE-family runs")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=12345)
    args = parser.parse_args()

    cfg = compose_train_config([f"env={args.env}"])
    per_trial = {}
    for method in args.methods:
        params = torch.load(args.runs / method / "params.pt")
        eta, tau = params["eta"], params["tau"]
        m, d = eta.shape
        eps = torch.randn(m, args.episodes, d, generator=torch.Generator().manual_seed(args.seed), dtype=eta.dtype)
        env = build_env(cfg.env, m * args.episodes)
        theta = eta.unsqueeze(-2) + tau.unsqueeze(-2) * eps
        returns = collect_linear(env, build_features(cfg.env, env), theta, horizon=cfg.env.horizon, gamma=cfg.env.gamma).returns
        per_trial[method] = returns.mean(-1)
        r = per_trial[method]
        print(f"{method}: {r.mean():.3f} ± {r.std() / math.sqrt(m):.3f}")
    for i, a in enumerate(args.methods):
        for b in args.methods[i + 1:]:
            diff = per_trial[a] - per_trial[b]
            print(f"{a} − {b}: {diff.mean():.3f} ± {diff.std() / math.sqrt(len(diff)):.3f} (paired)")


if __name__ == "__main__":
    main()
