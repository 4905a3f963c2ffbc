"""T4.1 (Table 4.1, §4.3.1) as tests: the variance reduction from IW-PGPE to IW-PGPE-OB lies
between the bounds of Thm 4.3 and grows with w_max, from the library's recipe
(:mod:`pgpe_rl.experiments.table4_1`): N′ = 10 samples from ρ′ = (−1.6, 1) reused at the thesis'
three targets, with 1000 trials (the thesis: 100) so that the growth is resolved.

At the thesis' targets (τ = 0.5 < τ′ = 1) the lower bound is vacuous (w_min among the samples is
~10⁻¹⁰, the bound ~10⁻⁹): asserting it could not fail. A fourth target near ρ′, ρ = (−1.55, 0.95)
(w_min ≈ 0.4, w_max ≈ 1.07), has both sides within a factor ~5 of the measured reduction, so
there both sides of Thm 4.3 can fail. Statistics are natural logs; thresholds: ``_util.py``.
"""

from __future__ import annotations

import math

import pytest

from pgpe_rl.experiments.table4_1 import Table41Config, run

from ._util import run_recipe

pytestmark = pytest.mark.statistical

SEED = 0
THESIS_TARGETS = [[-1.5, 0.5], [-0.8, 0.5], [-0.1, 0.5]]
NEAR = [-1.55, 0.95]


def claim_stats(seed: int) -> dict[str, float]:
    headline, _ = run_recipe(run, Table41Config, seed=seed, trials=1000, bootstrap=200, targets=THESIS_TARGETS + [NEAR])
    rows = headline["rows"]
    s: dict[str, float] = {}
    for r in rows:
        tag = f"eta={r['eta']}"
        for b in ("eta", "tau"):
            s[f"{tag} log upper/reduction {b}"] = math.log(r[f"upper_{b}"] / r[f"reduction_{b}"])
            if r["eta"] == NEAR[0]:
                s[f"{tag} log reduction/lower {b}"] = math.log(r[f"reduction_{b}"] / r[f"lower_{b}"])
    for (a, c) in ((0, 1), (1, 2)):
        for b in ("eta", "tau"):
            s[f"log reduction {b} eta={rows[c]['eta']} / eta={rows[a]['eta']}"] = math.log(rows[c][f"reduction_{b}"] / rows[a][f"reduction_{b}"])
    s["near w_min"] = rows[3]["w_min"]
    return s


LOWER = {  # 20-seed mean − 4 SD, rounded down (docs/testing.md)
    "eta=-1.5 log upper/reduction eta": 1.16, "eta=-1.5 log upper/reduction tau": 1.49,
    "eta=-0.8 log upper/reduction eta": 0.98, "eta=-0.8 log upper/reduction tau": 1.31,
    "eta=-0.1 log upper/reduction eta": 1.26, "eta=-0.1 log upper/reduction tau": 1.55,
    "eta=-1.55 log upper/reduction eta": 0.73, "eta=-1.55 log upper/reduction tau": 0.81,
    "eta=-1.55 log reduction/lower eta": 0.86, "eta=-1.55 log reduction/lower tau": 0.62,
    "log reduction eta eta=-0.8 / eta=-1.5": 0.36, "log reduction tau eta=-0.8 / eta=-1.5": 0.3,
    "log reduction eta eta=-0.1 / eta=-0.8": 0.38, "log reduction tau eta=-0.1 / eta=-0.8": 0.58,
}


@pytest.fixture(scope="module")
def stats():
    return claim_stats(SEED)


def test_the_near_target_has_a_lower_bound_that_can_fail(stats):
    assert stats["near w_min"] > 0.14, stats["near w_min"]


@pytest.mark.parametrize("name", list(LOWER))
def test_reduction_within_the_bounds_and_growing_with_w_max(stats, name):
    assert stats[name] > LOWER[name], (name, stats[name], LOWER[name])
