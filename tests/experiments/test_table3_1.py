"""Table 3.1's CSV has exactly the columns and method names of issue 6."""

from __future__ import annotations

import csv

from omegaconf import OmegaConf

from pgpe_rl.experiments.table3_1 import Table31Config, run


def test_csv_columns_and_methods(tmp_path):
    run(OmegaConf.structured(Table31Config(quick=True)), str(tmp_path))
    with open(tmp_path / "table3_1.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["method", "T", "var_eta", "var_tau", "bias_eta", "bias_tau"]
    names = ["REINFORCE", "REINFORCE-OB", "PGPE", "PGPE-MB", "PGPE-OB", "PGPE-MB-SyS", "PGPE-OB-SyS"]
    assert [r["method"] for r in rows] == names * 2
    assert [int(r["T"]) for r in rows] == [10] * 7 + [50] * 7
    assert all(float(r[k]) >= 0 for r in rows for k in ("var_eta", "var_tau", "bias_eta", "bias_tau"))
