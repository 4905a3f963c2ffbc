"""F4.2 (Fig. 4.2, §4.3.1) as tests: the largest importance weight among the reused samples grows
over the iterations, for IW-PGPE and IW-PGPE-OB (each following its own estimate) and along the
true-gradient path of Fig. 4.1, from the library's recipe (:mod:`pgpe_rl.experiments.fig4_2`)
with the thesis' 20 runs, N = 10, T = 10, 10 iterations (the thesis: 20) and a 1000-sample true
gradient (10 000). Statistics: the natural log of the mean max weight at the last iteration
(it is 1 at the first), and the fraction of iterations at which the mean rose. Thresholds:
``_util.py``.
"""

from __future__ import annotations

import math

import pytest

from pgpe_rl.experiments.fig4_2 import TRUE_PATH, Fig42Config, run

from ._util import run_recipe

pytestmark = pytest.mark.statistical

SEED = 0
SERIES = ("IW-PGPE", "IW-PGPE-OB", TRUE_PATH)


def claim_stats(seed: int) -> dict[str, float]:
    headline, _ = run_recipe(run, Fig42Config, seed=seed, iterations=10, true_samples=1000)
    s: dict[str, float] = {}
    for name in SERIES:
        s[f"log last/first mean max weight {name}"] = math.log(headline[f"last_{name}"] / headline[f"first_{name}"])
        s[f"fraction of iterations rising {name}"] = headline[f"frac_increasing_{name}"]
    return s


# the log of the last mean max weight: 20-seed mean − 4 SD, rounded down; the mean rose at every
# one of the 9 iteration steps in all 20 seeds (SD 0), so that fraction must be 1
LOWER = {
    "log last/first mean max weight IW-PGPE": 0.48,
    "log last/first mean max weight IW-PGPE-OB": 0.95,
    f"log last/first mean max weight {TRUE_PATH}": 0.9,
}



@pytest.fixture(scope="module")
def stats():
    return claim_stats(SEED)


@pytest.mark.parametrize("name", list(LOWER))
def test_the_largest_weight_grows(stats, name):
    assert stats[name] > LOWER[name], (name, stats[name])


@pytest.mark.parametrize("series", SERIES)
def test_the_mean_largest_weight_rises_at_every_iteration(stats, series):
    assert stats[f"fraction of iterations rising {series}"] == 1.0, stats
