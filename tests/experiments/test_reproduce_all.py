"""recipes/reproduce_all.py --skip-done: after an interruption, only the recipes not finished run."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess

from tests.training._util import REPO


def _module():
    spec = importlib.util.spec_from_file_location("reproduce_all", os.path.join(REPO, "recipes", "reproduce_all.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_skip_done_runs_only_the_recipes_without_a_summary_of_this_scale(tmp_path, monkeypatch):
    """fig4_4 finished (its JSON, quick), fig4_5 finished at the other scale, table4_1 never ran:
    with --skip-done only fig4_5 and table4_1 are launched, and the table says which were done."""
    mod = _module()
    out = tmp_path / "reproduce"
    for rid, quick in (("fig4_4", True), ("fig4_5", False)):
        (out / rid).mkdir(parents=True)
        (out / rid / f"{rid}.json").write_text(json.dumps({"quick": quick, "wall_time_s": 1.5}))
    launched = []

    def fake_run(cmd, cwd=None):  # a recipe that finishes at once and writes its summary
        rid = os.path.basename(cmd[1])[:-3]
        launched.append(rid)
        (out / rid).mkdir(parents=True, exist_ok=True)
        (out / rid / f"{rid}.json").write_text(json.dumps({"quick": True, "wall_time_s": 0.25}))
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(mod.subprocess, "run", fake_run)
    ids = ["fig4_4", "fig4_5", "table4_1"]
    assert mod.main(["--quick", "--skip-done", "--out", str(out), "--only", *ids]) == 0
    assert launched == ["fig4_5", "table4_1"]
    table = (out / "summary.md").read_text()
    assert "| fig4_4 | 1.5 s | – | done earlier (--skip-done)" in table
    assert "2 of 3 ran, 1 done earlier" in table
    launched.clear()  # without the flag every recipe runs again
    assert mod.main(["--quick", "--out", str(out), "--only", *ids]) == 0
    assert launched == ids


def test_only_without_ids_is_an_error_not_every_recipe(capsys):
    """``--only`` with nothing after it ran every recipe (17 minutes at full scale) before session 41."""
    import pytest

    with pytest.raises(SystemExit) as stop:
        _module().main(["--quick", "--only"])
    assert stop.value.code == 2 and "argument --only: expected at least one argument" in capsys.readouterr().err
