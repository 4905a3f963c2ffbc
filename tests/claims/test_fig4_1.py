"""F4.1 (Fig. 4.1, §4.3.1) as tests: under data reuse IW-PGPE-OB has the lowest variance of the
η-gradient, NIW-PGPE has a large bias, and the optimal baseline adds no bias, from the library's
recipe (:mod:`pgpe_rl.experiments.fig4_1`) at the thesis' N = 10, T = 10 and 10 000-sample
reference, with M = 1000 trials (the thesis: 10 000) and 6 iterations (20).

η₁ is fixed at −1.569 (seed 0's draw, the reported run): "IW-PGPE-OB lowest" holds where the path
narrows p(θ|ρ), which depends on η₁ (docs/reproduction/fig4_1.md, robustness table); the seeds of
the threshold measurement vary every other stream. Statistics: natural logs of variance ratios,
and Bias²/noise-floor averaged over iterations (≈ 1 for an unbiased estimator). Thresholds:
``_util.py``.
"""

from __future__ import annotations

import math

import pytest

from pgpe_rl.experiments.fig4_1 import Fig41Config, run

from ._util import run_recipe

pytestmark = pytest.mark.statistical

SEED = 0
ITERATIONS = 6


def claim_stats(seed: int) -> dict[str, float]:
    headline, rows = run_recipe(run, Fig41Config, seed=seed, trials=1000, iterations=ITERATIONS, eta0=-1.569)
    s: dict[str, float] = {}
    for it in range(2, ITERATIONS + 1):
        v = {r["method"]: float(r["var_eta"]) for r in rows if int(r["iteration"]) == it}
        others = min(x for k, x in v.items() if k != "IW-PGPE-OB")
        s[f"iteration {it} log min(other)/IW-PGPE-OB var"] = math.log(others / v["IW-PGPE-OB"])
    s["min over iterations log min(other)/IW-PGPE-OB var"] = min(s.values())
    s["log NIW-PGPE bias2/floor"] = math.log(headline["bias2_over_floor_NIW-PGPE"])
    s["IW-PGPE bias2/floor"] = headline["bias2_over_floor_IW-PGPE"]
    s["IW-PGPE-OB (leave-one-out) bias2/floor"] = headline["bias2_loo_over_floor_IW-PGPE-OB"]
    s["IW-PGPE-OB (plug-in) bias2/floor"] = headline["bias2_over_floor_IW-PGPE-OB"]
    return s


LOWER = {"min over iterations log min(other)/IW-PGPE-OB var": 0.02, "log NIW-PGPE bias2/floor": 4.29}
UPPER = {"IW-PGPE bias2/floor": 4.48, "IW-PGPE-OB (leave-one-out) bias2/floor": 3.59, "IW-PGPE-OB (plug-in) bias2/floor": 5.16}


@pytest.fixture(scope="module")
def stats():
    return claim_stats(SEED)


def test_iw_pgpe_ob_has_the_lowest_variance_from_iteration_2_on(stats):
    name = "min over iterations log min(other)/IW-PGPE-OB var"
    assert stats[name] > LOWER[name], {k: v for k, v in stats.items() if k.startswith("iteration")}


def test_niw_pgpe_has_a_large_bias(stats):
    name = "log NIW-PGPE bias2/floor"
    assert stats[name] > LOWER[name], stats[name]


@pytest.mark.parametrize("name", list(UPPER))
def test_importance_weighting_and_the_optimal_baseline_add_no_bias(stats, name):
    assert stats[name] < UPPER[name], (name, stats[name])
