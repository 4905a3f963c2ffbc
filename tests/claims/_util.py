"""What the claim tests share: one recipe run per module, and the thresholds' rule."""

from __future__ import annotations

import csv
import tempfile

from omegaconf import OmegaConf

# Every threshold below was set from the distribution of its statistic over 20 seeds
# (scripts/measure_thresholds.py claims; docs/testing.md): a lower threshold is the 20-seed
# mean − 4 SD of the statistic (rounded down), an upper one the mean + 4 SD (rounded up), so a
# test at the one seed it runs is 4 standard errors of that statistic from failing, and every
# lower threshold of a log-ratio is > 0, i.e. the claim itself holds with that margin.
K_SD = 4.0


def run_recipe(run, schema, **overrides) -> tuple[dict, list[dict]]:
    """Run one experiment recipe (``pgpe_rl.experiments.<id>.run``) in a temporary folder; return its
    headline dict and the rows of its CSV."""
    cfg = OmegaConf.structured(schema(**overrides))
    with tempfile.TemporaryDirectory() as out:
        headline = run(cfg, out)
        name = schema.__name__.removesuffix("Config")
        csv_name = {"Table31": "table3_1", "Table41": "table4_1", "Fig41": "fig4_1", "Fig42": "fig4_2"}[name]
        with open(f"{out}/{csv_name}.csv") as f:
            rows = list(csv.DictReader(f))
    return headline, rows
