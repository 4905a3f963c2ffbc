"""Measure the distribution over seeds of every statistic a statistical test asserts on, to set its
threshold (docs/testing.md records the numbers this printed).

    python scripts/measure_thresholds.py estimators --seeds 20 > estimators.json
    python scripts/measure_thresholds.py claims --seeds 20 > claims.json
    python scripts/measure_thresholds.py winning --first 7 --seeds 20 > winning.json

Each group calls the same helper functions the tests call (tests/estimators/test_statistics.py,
tests/estimators/test_bounds.py, tests/claims/*), with seeds 0 … S−1 instead of the tests' one
fixed seed, and prints per statistic its mean, SD, min and max as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections import defaultdict

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _estimators(seed: int) -> dict[str, float]:
    from tests.estimators import test_bounds as tb
    from tests.estimators import test_statistics as ts

    out = {}
    gen = lambda: torch.Generator().manual_seed(seed)  # noqa: E731
    for v in ts.BASELINE_VARIANTS:
        est, truth = ts._baseline_vs_population(gen(), v)
        out[f"baseline z: {v}"] = ts._z(est, truth).max().item()
    for name in ts.UNBIASED:
        z, ratio = ts.unbiased_stats(gen(), name)
        out[f"unbiased z: {name}"] = z
        if ratio is not None:
            out[f"variance ratio: {name}"] = ratio
    for fn in ("thm_3_4_excess_z", "thm_4_2_excess_z", "reinforce_excess_z"):
        out[f"excess z: {fn}"] = max(getattr(ts, fn)(gen()).values())
    for behaviour, label in ((False, "REINFORCE-OB"), (True, "IW-REINFORCE-OB")):
        s = ts.reinforce_stats(gen(), behaviour)
        for k, v in s.items():
            out[f"reinforce {k}: {label}"] = v
    if hasattr(tb, "bounds_stats"):
        for k, v in tb.bounds_stats(gen).items():
            out[f"bounds: {k}"] = v
    return out


def _claims(seed: int) -> dict[str, float]:
    out = {}
    for mod in ("test_table3_1", "test_table4_1", "test_fig4_1", "test_fig4_2"):
        m = __import__(f"tests.claims.{mod}", fromlist=["claim_stats"])
        for k, v in m.claim_stats(seed).items():
            out[f"{mod}: {k}"] = v
    return out


def _winning(seed: int) -> dict[str, float]:
    import tempfile

    from tests.training.test_winning import winning_stats

    with tempfile.TemporaryDirectory() as d:
        return winning_stats(seed, d)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("group", choices=["estimators", "claims", "winning"])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--first", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    values: dict[str, list[float]] = defaultdict(list)
    fn = {"estimators": _estimators, "claims": _claims, "winning": _winning}[args.group]
    for seed in range(args.first, args.first + args.seeds):
        for k, v in fn(seed).items():
            values[k].append(float(v))
        print(f"seed {seed} done", file=sys.stderr, flush=True)
    summary = {}
    for k, v in values.items():
        n = len(v)
        mean = sum(v) / n
        sd = math.sqrt(sum((x - mean) ** 2 for x in v) / (n - 1)) if n > 1 else float("nan")
        summary[k] = {"n": n, "mean": mean, "sd": sd, "min": min(v), "max": max(v), "mean+4sd": mean + 4 * sd, "mean-4sd": mean - 4 * sd}
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
