"""What it takes to win: IW-PGPE-OB+ built up from the thesis' method, then taken apart.

    python benchmarks/ablation.py [--task mountain_car reach_2dof] [--out outputs/ablation]

Runs on the **tuning seeds** (base seed 1; ``benchmarks/peers.py`` reports base seed 0, which
no choice here has seen), with the protocol of ``benchmarks/peers.py`` (same tasks, N, budget,
threshold, initial η, evaluation), pgpe_rl only (no peers needed). Each row is one
``configs/algo/<base>.yaml`` plus overrides; all seeds of a row are trials of one batched run.
Prints and writes a markdown table per task (``<out>/ablation.md``) with the same columns as the
peers table. ``docs/winning.md`` reads it.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

_HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("peers_harness", _HERE / "peers.py")
peers = importlib.util.module_from_spec(_spec)
sys.modules["peers_harness"] = peers
_spec.loader.exec_module(peers)

import torch  # noqa: E402

PLUS = "iw_pgpe_ob_plus"
TUNING_SEED = 1
SEEDS = {"mountain_car": 40, "reach_2dof": 20}

NO_RESTARTS = {"algo.restart.patience": None, "algo.restart.fresh_eta": False, "algo.restart.keep_best": False}

#: (label, configs/algo/<base>.yaml, overrides, tasks): built up, then one piece off or on at a time
ROWS: list[tuple[str, str, dict, tuple[str, ...]]] = [
    ("IW-PGPE-OB (thesis: all records, ε = c/‖∇ρĴ‖)", "iw_pgpe_ob", {}, ("mountain_car", "reach_2dof")),
    ("Truncated IW-PGPE-OB (thesis: w ≤ 2, last 5 iterations)", "truncated_iw_pgpe_ob", {}, ("mountain_car", "reach_2dof")),
    ("+ trust-region step (c = 0.5 in the Fisher metric)", "truncated_iw_pgpe_ob",
     {"algo.optim.kind": "trust_region", "algo.optim.lr": 0.5}, ("mountain_car", "reach_2dof")),
    ("+ 8 re-weighted steps per iteration, |Δτ/τ| ≤ 0.2", "truncated_iw_pgpe_ob",
     {"algo.optim.kind": "trust_region", "algo.optim.lr": 0.5, "algo.optim.updates_per_iteration": 8, "algo.optim.tau_max_change": 0.2},
     ("mountain_car", "reach_2dof")),
    ("+ τ × 4 on a plateau (up to 8)", PLUS, NO_RESTARTS, ("mountain_car", "reach_2dof")),
    ("+ restarts (5 iterations without a better return: fresh η, keep the best search) = IW-PGPE-OB+", PLUS, {},
     ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ without keeping the best search", PLUS, {"algo.restart.keep_best": False}, ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ restarting around η (no fresh η)", PLUS, {"algo.restart.fresh_eta": False}, ("reach_2dof",)),
    ("IW-PGPE-OB+ with restart patience 10", PLUS, {"algo.restart.patience": 10}, ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ without late restarts (none with fewer than 5 iterations left)", PLUS,
     {"algo.restart.skip_late": True}, ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ + direction average (β = 0.9 over the trust region's step directions)", PLUS,
     {"algo.optim.direction_average": 0.9}, ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ with ties as progress (a search sampling its best again is not stale)", PLUS,
     {"algo.restart.ties_are_progress": True}, ("mountain_car",)),
    ("IW-PGPE-OB+ without IW reuse (on-policy, 1 step)", PLUS,
     {"algo.weighting": "none", "algo.truncation": None, "algo.window": 1, "algo.optim.updates_per_iteration": 1},
     ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ without IW reuse and without restarts", PLUS,
     {"algo.weighting": "none", "algo.truncation": None, "algo.window": 1, "algo.optim.updates_per_iteration": 1, **NO_RESTARTS},
     ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ without truncation", PLUS, {"algo.truncation": None}, ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ reusing all records", PLUS, {"algo.window": None}, ("mountain_car",)),
    ("IW-PGPE-OB+ without the optimal baseline", PLUS, {"algo.baseline": "none"}, ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ with the thesis' step ε = c/‖∇ρĴ‖", PLUS, {"algo.optim.kind": "normalized", "algo.optim.lr": None},
     ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ with 1 step per iteration", PLUS, {"algo.optim.updates_per_iteration": 1}, ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ without the bound on Δτ/τ", PLUS, {"algo.optim.tau_max_change": None}, ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ without plateau growth", PLUS, {"algo.explore.growth": None}, ("mountain_car",)),
    ("IW-PGPE-OB+ with τ₀ = 8 instead of plateau growth", PLUS, {"algo.explore.growth": None, "algo.explore.tau0": 8.0},
     ("mountain_car",)),
    ("IW-PGPE-OB+ with 4 steps per iteration", PLUS, {"algo.optim.updates_per_iteration": 4}, ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ with c = 1, 4 steps (the first choice)", PLUS, {"algo.optim.lr": 1.0, "algo.optim.updates_per_iteration": 4},
     ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ + stop a trial's steps at ESS < 0.3 n", PLUS, {"algo.optim.min_ess": 0.3}, ("mountain_car",)),
    ("IW-PGPE-OB+ + centred ranks", PLUS, {"algo.shaping": "centered_rank"}, ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ + symmetric sampling", PLUS, {"algo.symmetric": True}, ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ + per-coordinate optimal baseline", PLUS, {"algo.baseline": "optimal_per_coordinate"}, ("mountain_car",)),
    ("IW-PGPE-OB+ + leave-one-out baseline", PLUS, {"algo.leave_one_out": True}, ("mountain_car",)),
    ("IW-PGPE-OB (thesis) + max-ESS window (the newest K iterations of largest ESS)", "iw_pgpe_ob",
     {"algo.reuse_window": "max_ess"}, ("mountain_car", "reach_2dof")),
    ("Truncated IW-PGPE-OB + max-ESS window", "truncated_iw_pgpe_ob", {"algo.reuse_window": "max_ess"},
     ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ + max-ESS window", PLUS, {"algo.reuse_window": "max_ess"}, ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB+ without truncation + max-ESS window", PLUS, {"algo.truncation": None, "algo.reuse_window": "max_ess"},
     ("mountain_car", "reach_2dof")),
    ("IW-PGPE-OB + evotorch's recipe (ClipUp 1.0, ranks, natural, SyS, τ step 0.1, |Δτ/τ| ≤ 0.2, last 5)", "iw_pgpe_ob",
     {"algo.optim.kind": "clipup", "algo.optim.lr": 1.0, "algo.optim.tau_lr": 0.1, "algo.optim.tau_max_change": 0.2,
      "algo.shaping": "centered_rank", "algo.natural": True, "algo.symmetric": True, "algo.window": 5},
     ("mountain_car", "reach_2dof")),
    ("PGPE + evotorch's recipe, in pgpe_rl (on-policy)", "pgpe",
     {"algo.optim.kind": "clipup", "algo.optim.lr": 1.0, "algo.optim.tau_lr": 0.1, "algo.optim.tau_max_change": 0.2,
      "algo.shaping": "centered_rank", "algo.natural": True, "algo.symmetric": True},
     ("mountain_car", "reach_2dof")),
]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", nargs="+", default=list(SEEDS), choices=list(SEEDS))
    ap.add_argument("--out", default="outputs/ablation")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="2 seeds, 3 iterations, the first 3 rows: a smoke run")
    ap.add_argument("--rows", nargs="+", metavar="TEXT", help="only the rows whose label contains one of these")
    ap.add_argument("--reach-model", choices=sorted(peers.REACH_THRESHOLDS), default="balanced",
                    help="reach-2dof's env.reach_model ('original': the model IW-PGPE-OB+ was chosen on)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    md = []
    t0 = time.perf_counter()
    for name in args.task:
        task = peers.TASKS[name].with_reach_model(args.reach_model)
        ev = peers.Evaluator(task)
        seeds, iterations = (2, 3) if args.quick else (SEEDS[name], None)
        rows = [r for r in ROWS if name in r[3] and (not args.rows or any(t in r[0] for t in args.rows))]
        rows = rows[: 3 if args.quick else None]
        print(f"{name}: {seeds} tuning seeds (base seed {TUNING_SEED})")
        out = []
        for label, algo, overrides, _ in rows:
            r = peers.run_ours(task, ev, label, algo, overrides, seeds, TUNING_SEED, iterations)
            r.setting = ", ".join(f"{k.removeprefix('algo.')}={v}" for k, v in overrides.items()) or f"{algo}.yaml"
            s = peers.summary(r, task)
            out.append(s)
            print(f"  {label:70s} median {peers._fmt_eps(s['median'], task.budget):>6s} success {100 * s['success']:3.0f} %", flush=True)
        md.extend([peers.table(out, task, seeds), ""])
    text = "\n".join(md)
    print("\n" + text)
    with open(os.path.join(args.out, "ablation.md"), "w") as f:
        f.write(text + "\n")
    print(f"\nwall time {time.perf_counter() - t0:.0f} s (shared machine)")


if __name__ == "__main__":
    main()
