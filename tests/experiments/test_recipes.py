"""Every experiment recipe's quick version runs and writes its CSV, PNG and JSON.

One recipe runs as the user runs it, its own process (``python recipes/<id>.py quick=true``); the
others run one after another in one more process (``tests/experiments/_run_recipes.py``: the
same ``recipes/<id>.py`` as ``__main__``, the same arguments), which saves the suite an interpreter
start and an import of torch per recipe.
"""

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


#: The recipe that runs in a process of its own, as a user runs it.
OWN_PROCESS = "fig4_4"


@pytest.fixture(scope="module")
def shared_run(tmp_path_factory):
    """Every recipe but ``OWN_PROCESS``, quick, in one process: (output dir, outcomes, its output)."""
    out = tmp_path_factory.mktemp("recipes")
    ids = [r for r in RECIPES if r != OWN_PROCESS]
    # HYDRA_FULL_ERROR: a failing recipe raises (its traceback is recorded) instead of exiting
    proc = subprocess.run([sys.executable, os.path.join(REPO, "tests", "experiments", "_run_recipes.py"), str(out), *ids],
                          cwd=str(out), capture_output=True, text=True, timeout=1800,
                          env={**os.environ, "HYDRA_FULL_ERROR": "1"})
    path = out / "outcomes.json"
    outcomes = json.loads(path.read_text()) if path.exists() else {}
    return out, outcomes, proc.stdout[-3000:] + proc.stderr[-3000:]


@pytest.mark.parametrize("rid", RECIPES)
def test_quick_recipe_writes_csv_png_json(tmp_path, rid, request):
    if rid == OWN_PROCESS:
        out = tmp_path / rid
        proc = subprocess.run(
            [sys.executable, os.path.join(REPO, "recipes", f"{rid}.py"), "quick=true", f"out_dir={out}"],
            cwd=str(tmp_path), capture_output=True, text=True, timeout=600,
        )
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        # out_dir=<dir> is the run's one directory: Hydra's .hydra/ there too, nothing under
        # outputs/ (before session 42 Hydra's files went to outputs/experiment/<id>/<time>)
        assert (out / ".hydra" / "config.yaml").exists() and sorted(p.name for p in tmp_path.iterdir()) == [rid]
        assert (out / f"{rid}.log").exists()  # Hydra's log named after the recipe (it was common.log)
    else:
        root, outcomes, log = request.getfixturevalue("shared_run")
        assert rid in outcomes, f"{rid} did not run; the recipes' process ended with: {log}"
        assert outcomes[rid]["returncode"] == 0, (outcomes[rid]["error"] or "") + log
        out = root / rid
    for ext in ("csv", "png", "json"):
        assert (out / f"{rid}.{ext}").stat().st_size > 0, (rid, ext)
    with open(out / f"{rid}.csv") as f:
        assert len(f.read().splitlines()) >= 2
    summary = json.loads((out / f"{rid}.json").read_text())
    # the JSON reports its wall time (REPRODUCTION.md quotes it); its value is not tested
    assert summary["quick"] is True and isinstance(summary["wall_time_s"], (int, float))


def test_a_recipes_sizes_and_methods_are_checked_before_it_runs(tmp_path):
    """``runs=0`` failed deep inside ("num_envs must be a positive int") and an unknown method with a
    bare KeyError before session 41: now one line naming the key, exit 1, and no recipe output."""
    import pytest
    from omegaconf import OmegaConf

    from pgpe_rl.experiments import fig3_1, fig4_4
    from pgpe_rl.experiments.common import check_recipe_config

    with pytest.raises(ValueError, match=r"runs=0: must be ≥ 1"):
        check_recipe_config(OmegaConf.create({"runs": 0, "episodes": 5, "seed": 0}), fig3_1)
    with pytest.raises(ValueError, match=r"n_samples=-2: must be ≥ 1"):
        check_recipe_config(OmegaConf.create({"n_samples": -2}), fig4_4)
    with pytest.raises(ValueError, match=r"'FOO' is not a method of this recipe; it knows 'REINFORCE', "):
        check_recipe_config(OmegaConf.create({"methods": ["PGPE", "FOO"]}), fig3_1)
    with pytest.raises(ValueError, match=r"'REINFORCE' is not a method of this recipe; it knows 'PGPE', 'PGPE-OB', 'NIW-PGPE'"):
        check_recipe_config(OmegaConf.create({"methods": ["REINFORCE"]}), fig4_4)  # the toy's reuse methods
    check_recipe_config(OmegaConf.create({"runs": 1, "seed": 0, "methods": ["PGPE-OB"]}), fig3_1)
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, os.path.join(REPO, "recipes", "fig3_1.py"), "runs=0", f"out_dir={out}"],
                          cwd=str(tmp_path), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1 and proc.stderr.strip().splitlines()[-2] == "ValueError: runs=0: must be ≥ 1", proc.stderr
    # checked before Hydra makes a directory (session 42: before, .hydra/ was left in the run directory)
    assert list(tmp_path.iterdir()) == [], list(tmp_path.iterdir())
    # a multirun's job is checked too (in the job: its directory exists by then)
    proc = subprocess.run([sys.executable, os.path.join(REPO, "recipes", "fig3_1.py"), "-m", "runs=0",
                           f"hydra.sweep.dir={tmp_path / 'sweep'}"], cwd=str(tmp_path), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1 and proc.stderr.strip().splitlines()[-1] == "ValueError: runs=0: must be ≥ 1", proc.stderr
    assert not list((tmp_path / "sweep").rglob("fig3_1.csv"))


@pytest.mark.parametrize("rid", RECIPES)
def test_quick_refuses_the_sizes_it_replaces_and_names_only_fields_of_the_recipe(rid):
    """``quick=true seeds=3`` ran fig4_4's 20 smoke seeds and saved ``seeds: 3`` before session 41.
    Each recipe's QUICK_FIXES (the sizes its smoke version replaces) are fields of its config, and
    one of them beside quick=true is refused naming it; other settings (the seed) pass."""
    import dataclasses
    import importlib

    from omegaconf import OmegaConf

    from pgpe_rl.experiments.common import check_quick_overrides

    module = importlib.import_module(f"pgpe_rl.experiments.{rid}")
    fixed = module.QUICK_FIXES
    fields = {f.name for obj in vars(module).values() if dataclasses.is_dataclass(obj) and isinstance(obj, type)
              for f in dataclasses.fields(obj)}
    assert fixed and set(fixed) <= fields, (rid, set(fixed) - fields)
    quick, full = OmegaConf.create({"quick": True}), OmegaConf.create({"quick": False})
    with pytest.raises(ValueError, match=rf"quick=true runs {rid}'s smoke sizes .*: {fixed[0]}=3 would not be used"):
        check_quick_overrides(quick, module, ["quick=true", f"{fixed[0]}=3", "seed=1"], rid)
    check_quick_overrides(quick, module, ["quick=true", "seed=1"], rid)
    check_quick_overrides(full, module, [f"{fixed[0]}=3"], rid)


def test_a_reach_recipes_film_camera_and_steps_are_checked_before_it_trains():
    """Before session 44 these failed only after every method had trained (fig4_14: ~9 min), the
    first two with a bare KeyError (an outside probe). Each is refused before anything runs."""
    import pytest
    from omegaconf import OmegaConf

    from pgpe_rl.experiments import fig4_9, fig4_12, fig4_14
    from pgpe_rl.experiments.common import check_recipe_config

    base = OmegaConf.structured(fig4_9.Fig49Config)
    for module in (fig4_9, fig4_12, fig4_14):
        check_recipe_config(base, module)
    for change, match in [({"methods": ["pgpe_ob"]}, r"film_method='iw_pgpe_ob': the filmstrip .* methods=\['pgpe_ob'\]"),
                          ({"film_method": "nope"}, r"film_method='nope'"),
                          ({"camera": "top"}, r"camera='top': the model's cameras are side, front"),
                          ({"film_steps": [0, 500]}, r"film_steps=\[0, 500\]: \[500\] outside the episode's steps 0..100"),
                          ({"reach_radius": -1.0}, r"reach_radius=-1.0: must be > 0"),
                          ({"trace_iterations": [99]}, r"trace_iterations=\[99\]: \[99\] outside the run's iterations 0..50"),
                          ({"methods": ["pgpe_ob", "iw_pgpe_ob", "pgpe_ob"]}, r"a method is named twice")]:
        cfg = OmegaConf.merge(base, change)
        for module in (fig4_9, fig4_12, fig4_14):
            with pytest.raises(ValueError, match=match):
                check_recipe_config(cfg, module)
    check_recipe_config(OmegaConf.merge(base, {"methods": ["iw_pgpe_ob_plus"], "film_method": "iw_pgpe_ob_plus"}), fig4_9)


def test_a_recipes_pass_through_training_overrides_are_checked_before_it_runs():
    """fig4_7's ``overrides`` and the reach recipes' ``train_overrides`` before session 44: a key
    the recipe sets itself (``trials=5``) trained 5 trials while the recipe's standard errors and
    title used its own 2, and a bad value failed after the output directory existed, as a
    traceback (an outside probe)."""
    import pytest
    from omegaconf import OmegaConf

    from pgpe_rl.experiments import fig4_7, fig4_9
    from pgpe_rl.experiments.common import check_recipe_config

    cases = [(fig4_7, fig4_7.Fig47Config, "overrides"), (fig4_9, fig4_9.Fig49Config, "train_overrides")]
    for module, schema, key in cases:
        base = OmegaConf.structured(schema)
        for bad, match in [(["trials=5"], r"trials is set by the recipe itself"), (["algo=rwr"], r"algo is set by the recipe itself"),
                           (["env.gamma=-1"], r"ConfigError: env.gamma="), (["algo.lrr=1"], r"Could not override 'algo.lrr'"),
                           (["[x"], r"not Hydra overrides")]:
            with pytest.raises(ValueError, match=rf"^{key}=\[.*\]: .*{match}"):
                check_recipe_config(OmegaConf.merge(base, {key: bad}), module)
    check_recipe_config(OmegaConf.merge(OmegaConf.structured(fig4_7.Fig47Config), {"overrides": ["env.force_bound=0.25"]}), fig4_7)
    check_recipe_config(OmegaConf.merge(OmegaConf.structured(fig4_9.Fig49Config), {"train_overrides": ["env.reach_model=original"]}), fig4_9)


def test_ctrl_c_in_a_recipe_says_how_to_go_on_in_a_few_lines_and_exits_130(tmp_path):
    """Before session 44 SIGINT in a recipe printed ~50 lines of KeyboardInterrupt traceback and
    exited 1 (an outside probe); pgpe-train already gave two lines and status 130. The same
    command again then runs the recipe to the end (its runs start over)."""
    import signal
    import time

    script = os.path.join(REPO, "recipes", "fig4_7.py")
    start = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
             f"sys.argv = [{script!r}, *sys.argv[1:]]; runpy.run_path({script!r}, run_name='__main__')")
    out = tmp_path / "fig4_7"
    args = ["methods=[pgpe_ob]", "trials=2", "iterations=100000", "eval_every=100000", "eval_episodes=2", f"out_dir={out}"]
    proc = subprocess.Popen([sys.executable, "-c", start, *args], cwd=str(tmp_path), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    t0 = time.monotonic()
    while not (out / "runs" / "pgpe_ob" / "config.yaml").exists():  # training has started
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() - t0 < 600, "timed out waiting for the run to start"  # a guard against hangs
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    text, _ = proc.communicate(timeout=300)
    assert proc.returncode == 130, text
    assert "Traceback" not in text and "fig4_7: interrupted;" in text and "The same command again starts its runs over" in text, text
    again = subprocess.run([sys.executable, script, "methods=[pgpe_ob]", "quick=true", f"out_dir={out}"], cwd=str(tmp_path),
                           capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and (out / "fig4_7.json").exists(), again.stderr[-2000:]
