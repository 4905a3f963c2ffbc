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


def test_a_recipe_rerun_into_its_own_out_dir_regenerates_its_method_runs(tmp_path):
    """Before session 44 a recipe that trains per method (fig4_7, fig3_6, fig4_5, the reach
    recipes) failed when rerun into an out_dir holding its runs: RunDirectoryError pointing at a
    resume= the recipes do not take, so reproduce_all.py --skip-done could not go on after a
    Ctrl-C (an outside probe). The rerun now starts each method's run over, and ends with the same
    results; a run directory that a live process holds is left alone."""
    import socket
    import sys

    import pytest

    from pgpe_rl.experiments.common import start_over
    from pgpe_rl.train import RUN_LOCK, RunDirectoryError

    out = tmp_path / "fig4_5"
    cmd = [sys.executable, os.path.join(REPO, "recipes", "fig4_5.py"), "quick=true", f"out_dir={out}"]
    first = subprocess.run(cmd, capture_output=True, text=True, cwd=str(tmp_path))
    assert first.returncode == 0, first.stderr[-2000:]
    before = (out / "fig4_5.csv").read_text()
    again = subprocess.run(cmd, capture_output=True, text=True, cwd=str(tmp_path))
    assert again.returncode == 0, again.stderr[-2000:]
    assert (out / "fig4_5.csv").read_text() == before
    held = out / "runs" / "held"
    held.mkdir(parents=True)
    (held / "keep.txt").write_text("x")
    (held / RUN_LOCK).write_text(f"{socket.gethostname()} {os.getppid()}\n")  # a live process's claim
    with pytest.raises(RunDirectoryError):
        start_over(str(held))
    assert (held / "keep.txt").exists()


def test_an_out_that_is_a_file_is_refused_before_any_recipe_runs(tmp_path, capsys):
    """Before session 44 the first recipe ran, then a FileExistsError traceback (an outside probe)."""
    import pytest

    mod = _module()
    out = tmp_path / "afile"
    out.write_text("")
    with pytest.raises(SystemExit) as stop:
        mod.main(["--quick", "--only", "fig4_7", "--out", str(out)])
    assert stop.value.code == 2 and f"--out {out}: a file, not a directory" in capsys.readouterr().err
