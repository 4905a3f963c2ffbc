"""Every experiment recipe's quick version runs as a subprocess and writes its CSV, PNG and JSON."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
NOT_EXPERIMENTS = {"train.py", "reproduce_all.py"}
RECIPES = sorted(f[:-3] for f in os.listdir(os.path.join(REPO, "recipes")) if f.endswith(".py") and f not in NOT_EXPERIMENTS)


def test_every_recipe_has_a_config_and_a_module():
    for rid in RECIPES:
        assert os.path.exists(os.path.join(REPO, "configs", "experiment", f"{rid}.yaml")), rid
        assert os.path.exists(os.path.join(REPO, "pgpe_rl", "experiments", f"{rid}.py")), rid


@pytest.mark.parametrize("rid", RECIPES)
def test_quick_recipe_writes_csv_png_json(tmp_path, rid):
    out = tmp_path / rid
    proc = subprocess.run(
        [sys.executable, os.path.join(REPO, "recipes", f"{rid}.py"), "quick=true", f"hydra.run.dir={out}"],
        cwd=str(tmp_path), capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for ext in ("csv", "png", "json"):
        assert (out / f"{rid}.{ext}").stat().st_size > 0, (rid, ext)
    with open(out / f"{rid}.csv") as f:
        assert len(f.read().splitlines()) >= 2
    summary = json.loads((out / f"{rid}.json").read_text())
    # the JSON reports its wall time (REPRODUCTION.md quotes it); its value is not tested
    assert summary["quick"] is True and isinstance(summary["wall_time_s"], (int, float))
