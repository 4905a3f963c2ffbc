"""A reuse window sized by effective sample size, measured before it is built (issue 13, 3).

    python benchmarks/ess_window.py [--task mountain_car reach_2dof] [--reach-model original]

For each method row, the same run twice on the **tuning seeds** of ``benchmarks/ablation.py``
(base seed 1, its protocol and table): once with the method's fixed window (the last
``algo.window`` iterations, all of them where it is null), once with the window chosen per trial
and per iteration as the newest K iterations of it whose records have the largest Kish ESS,
(Σ w)²/Σ w², under the ρ the iteration starts from, w the importance weights after the method's
truncation. Adding an iteration whose weights are small raises the ESS a little; adding one that
holds a few large weights lowers it; so the rule drops old samplers only where their records
would carry the estimate.

The library has no such option yet: every estimator path would need a per-record mask. This
script measures the rule through the loss module as it is: a record outside the chosen window
gets log q + 10²⁰, so that its weight exp(log p − log q) is exactly 0 in float64 (and its share of
the optimal baseline too), while the estimate stays (1/N) Σ over the whole fixed window. The
estimate is then the windowed one times n_K/N per trial, a scale the rows' steps do not see:
ε = c/‖∇ρĴ‖ (the thesis' step) and the trust-region step both normalise the gradient. Only
rows with such a step are run here.

Prints the ablation table with both versions of each row and the mean K chosen.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import sys
import time
from pathlib import Path

_HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("ablation_harness", _HERE / "ablation.py")
ablation = importlib.util.module_from_spec(_spec)
sys.modules["ablation_harness"] = ablation
_spec.loader.exec_module(ablation)
peers = ablation.peers

import torch  # noqa: E402

from pgpe_rl import train as train_module  # noqa: E402
from pgpe_rl.estimators import hyper_log_prob  # noqa: E402

#: a log q offset that makes a weight exactly 0: exp(−10²⁰ − max log w) underflows in any dtype
_OUTSIDE = 1e20

#: (label, configs/algo/<base>.yaml, overrides): rows whose step normalises the gradient
ROWS = [
    ("IW-PGPE-OB (thesis: all records, ε = c/‖∇ρĴ‖)", "iw_pgpe_ob", {}),
    ("Truncated IW-PGPE-OB (thesis: w ≤ 2, last 5 iterations)", "truncated_iw_pgpe_ob", {}),
    ("IW-PGPE-OB+", ablation.PLUS, {}),
    ("IW-PGPE-OB+ without truncation", ablation.PLUS, {"algo.truncation": None}),
]


def max_ess_window(log_w: torch.Tensor, iteration: torch.Tensor) -> torch.Tensor:
    """``[*B, N]`` log-weights and iteration indices (oldest first) → ``[*B, N]`` bool: per trial,
    the records of the newest K iterations, K maximising (Σ w)²/Σ w² over those records (the
    smallest such K on a tie)."""
    w = (log_w - log_w.amax(-1, keepdim=True)).exp()  # ≤ 1, one of them 1 per trial
    its = torch.unique(iteration)
    newest = its.max()
    masks = torch.stack([iteration > newest - k for k in range(1, len(its) + 1)])  # [K, *B, N]
    wk = w * masks
    ess = wk.sum(-1).square() / wk.square().sum(-1).clamp_min(torch.finfo(w.dtype).tiny)  # [K, *B]
    best = ess.argmax(0)  # the first maximum: the smallest K
    return torch.take_along_dim(masks, best[None, ..., None], 0)[0]


class ESSWindow:
    """Patches ``pgpe_rl.train._Run.iterate`` so that each run's ``store.read()`` (the window the
    loss and the re-weighted steps of the iteration use) comes back with the weights of the
    records outside each trial's max-ESS window zeroed, and counts the K it chose."""

    def __init__(self):
        self.ks: list[float] = []

    def __enter__(self):
        self._iterate = train_module._Run.iterate
        rule = self

        def iterate(run, it):
            if "read" not in vars(run.store):  # once per run: the instance's read, wrapped
                read = run.store.read
                run.store.read = lambda: rule.choose(run, read())
            return rule._iterate(run, it)

        train_module._Run.iterate = iterate
        return self

    def __exit__(self, *exc):
        train_module._Run.iterate = self._iterate

    def choose(self, run, window):
        if "sample_log_prob" not in window.keys():
            return window
        with torch.no_grad():
            hp = run.params
            log_q = window["sample_log_prob"]
            log_w = hyper_log_prob(window["theta"], hp.eta.detach(), hp.tau.detach()) - log_q
            c = run.cfg.algo.truncation
            if c is not None:
                log_w = log_w.clamp(max=math.log(c))
            inside = max_ess_window(log_w, window["iteration"])
            its = window["iteration"]
            k = its.max() - torch.where(inside, its, its.max()).amin(-1) + 1  # iterations kept
            self.ks.append(float(k.double().mean()))
            window = window.clone()
            window["sample_log_prob"] = torch.where(inside, log_q, log_q + _OUTSIDE)
        return window


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", nargs="+", default=list(ablation.SEEDS), choices=list(ablation.SEEDS))
    ap.add_argument("--out", default="outputs/ess_window")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="2 seeds, 3 iterations, one row: a smoke run")
    ap.add_argument("--reach-model", choices=sorted(peers.REACH_THRESHOLDS), default="original",
                    help="reach-2dof's env.reach_model (default 'original': the model IW-PGPE-OB+ was chosen on)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    md, t0 = [], time.perf_counter()
    for name in args.task:
        task = peers.TASKS[name].with_reach_model(args.reach_model)
        ev = peers.Evaluator(task)
        seeds, iterations = (2, 3) if args.quick else (ablation.SEEDS[name], None)
        print(f"{name}: {seeds} tuning seeds (base seed {ablation.TUNING_SEED})")
        out = []
        for label, algo, overrides in ROWS[: 1 if args.quick else None]:
            for ess in (False, True):
                if ess:
                    with ESSWindow() as rule:
                        r = peers.run_ours(task, ev, label, algo, overrides, seeds, ablation.TUNING_SEED, iterations)
                    mean_k = sum(rule.ks) / len(rule.ks)
                    r.setting = f"max-ESS window (mean K {mean_k:.1f})"
                else:
                    r = peers.run_ours(task, ev, label, algo, overrides, seeds, ablation.TUNING_SEED, iterations)
                    r.setting = f"fixed window ({algo}.yaml" + "".join(f", {k.removeprefix('algo.')}={v}" for k, v in overrides.items()) + ")"
                s = peers.summary(r, task)
                out.append(s)
                print(f"  {label:60s} {r.setting:40s} median {peers._fmt_eps(s['median'], task.budget):>6s} "
                      f"success {100 * s['success']:3.0f} %", flush=True)
        md.extend([peers.table(out, task, seeds), ""])
    text = "\n".join(md)
    print("\n" + text)
    with open(os.path.join(args.out, "ess_window.md"), "w") as f:
        f.write(text + "\n")
    print(f"\nwall time {time.perf_counter() - t0:.0f} s (shared machine)")


if __name__ == "__main__":
    main()
