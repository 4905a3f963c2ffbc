"""T3.1 (Table 3.1, §3.4.1) as tests: the variance orderings of the seven gradient estimators on
the toy task, and the bias of the unbiased ones, from the library's recipe
(:mod:`pgpe_rl.experiments.table3_1`) at its own setting (μ = η = −1.5, σ = τ = 1, N = 100,
T ∈ {10, 50}) with 200 runs (the thesis: 100) and the N = 1000 reference cut to 2 episodes (it
only feeds the JSON).

The claim's parts that hold (docs/reproduction/table3_1.md): REINFORCE ≫ PGPE; REINFORCE grows
strongly with T, PGPE barely; PGPE-OB < PGPE-MB < PGPE; PGPE-OB < REINFORCE-OB; SyS lowers MB's
η-variance and raises the τ-variance of MB and OB. The part that does not ("SyS raises OB's
η-variance") is not asserted. Statistics are natural logs of variance ratios; thresholds: see
``tests/claims/_util.py``.
"""

from __future__ import annotations

import math

import pytest

from pgpe_rl.experiments.table3_1 import Table31Config, run

from ._util import run_recipe

pytestmark = pytest.mark.statistical

SEED = 0
UNBIASED = ("REINFORCE", "PGPE", "PGPE-MB", "PGPE-MB-SyS")  # no plug-in b* (its O(1/N) bias is real)


def claim_stats(seed: int) -> dict[str, float]:
    headline, rows = run_recipe(run, Table31Config, seed=seed, runs=200, reference_episodes=2)
    var = {(r["method"], int(r["T"]), b): float(r[f"var_{b}"]) for r in rows for b in ("eta", "tau")}
    lr = lambda a, b: math.log(var[a] / var[b])  # noqa: E731
    s: dict[str, float] = {}
    for t in (10, 50):
        s[f"T{t} log REINFORCE/PGPE eta"] = lr(("REINFORCE", t, "eta"), ("PGPE", t, "eta"))
        s[f"T{t} log REINFORCE-OB/PGPE-OB eta"] = lr(("REINFORCE-OB", t, "eta"), ("PGPE-OB", t, "eta"))
        s[f"T{t} log MB-SyS/MB tau"] = lr(("PGPE-MB-SyS", t, "tau"), ("PGPE-MB", t, "tau"))
        s[f"T{t} log OB-SyS/OB tau"] = lr(("PGPE-OB-SyS", t, "tau"), ("PGPE-OB", t, "tau"))
        s[f"T{t} log MB/MB-SyS eta"] = lr(("PGPE-MB", t, "eta"), ("PGPE-MB-SyS", t, "eta"))
        for b in ("eta", "tau"):
            s[f"T{t} log PGPE/MB {b}"] = lr(("PGPE", t, b), ("PGPE-MB", t, b))
            s[f"T{t} log MB/OB {b}"] = lr(("PGPE-MB", t, b), ("PGPE-OB", t, b))
        for name in UNBIASED:
            info = headline["details"][f"{name}@T={t}"]
            for b in ("eta", "tau"):
                s[f"T{t} bias z {name} {b}"] = abs(info[f"mean_{b}"] - info[f"true_grad_{b}"]) / info[f"bias_{b}_se"]
    growth = {m: math.log(var[(m, 50, "eta")] / var[(m, 10, "eta")]) for m in ("REINFORCE", "PGPE")}
    s["log growth T50/T10 REINFORCE"] = growth["REINFORCE"]
    s["log growth T50/T10 PGPE"] = growth["PGPE"]
    s["log growth REINFORCE - log growth PGPE"] = growth["REINFORCE"] - growth["PGPE"]
    return s


# Lower thresholds of the log variance ratios: the 20-seed mean − 4 SD, rounded down, where that is
# > 0; where the claim holds by fewer than 4 SD at this size the threshold is 0 (the claim itself)
# and the margin in SD (mean/SD over 20 seeds) is stated; docs/testing.md has every mean and SD.
LOWER = {
    "T10 log REINFORCE/PGPE eta": 2.18,
    "T50 log REINFORCE/PGPE eta": 3.96,
    "T10 log REINFORCE-OB/PGPE-OB eta": 0.88,
    "T50 log REINFORCE-OB/PGPE-OB eta": 2.05,
    "T10 log PGPE/MB eta": 2.4,
    "T50 log PGPE/MB eta": 2.37,
    "T10 log PGPE/MB tau": 2.02,
    "T50 log PGPE/MB tau": 2.03,
    "T10 log MB/OB eta": 0.0,  # 3.7 SD
    "T50 log MB/OB eta": 0.03,
    "T10 log MB/OB tau": 0.31,
    "T50 log MB/OB tau": 0.45,
    "T10 log MB/MB-SyS eta": 0.0,  # 4.0 SD
    "T50 log MB/MB-SyS eta": 0.15,
    "T10 log MB-SyS/MB tau": 0.0,  # 3.0 SD
    "T50 log MB-SyS/MB tau": 0.0,  # 4.0 SD
    "T50 log OB-SyS/OB tau": 0.0,  # 2.7 SD
    "log growth REINFORCE - log growth PGPE": 1.37,
}
# not asserted: "T10 log OB-SyS/OB tau" holds by 1.6 SD only (it failed on 1 of the 20 seeds);
# "SyS raises OB's η-variance" does not hold (docs/reproduction/table3_1.md).
UPPER = {"log growth T50/T10 PGPE": 0.83}  # "PGPE barely grows": 20-seed mean + 4 SD
BIAS_Z_MAX = 4.0  # |mean − true gradient| / SE for the unbiased methods


@pytest.fixture(scope="module")
def stats():
    return claim_stats(SEED)


@pytest.mark.parametrize("name", list(LOWER))
def test_variance_ordering(stats, name):
    assert stats[name] > LOWER[name], (name, stats[name], LOWER[name])


def test_reinforce_grows_strongly_with_t_and_pgpe_barely(stats):
    for name, hi in UPPER.items():
        assert stats[name] < hi, (name, stats[name], hi)


def test_baselines_and_sys_do_not_bias_the_unbiased_estimators(stats):
    z = {k: v for k, v in stats.items() if " bias z " in k}
    assert len(z) == 2 * 2 * len(UNBIASED)
    assert max(z.values()) < BIAS_Z_MAX, z
