"""A missing optional package is an error that says which pip command installs it."""

from __future__ import annotations

import os
import sys
import tomllib

import pytest

from pgpe_rl._optional import OPTIONAL, install_hint, require

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _extras() -> set[str]:
    with open(os.path.join(REPO, "pyproject.toml"), "rb") as f:
        return set(tomllib.load(f)["project"]["optional-dependencies"])


@pytest.mark.parametrize("module", sorted(OPTIONAL))
def test_a_missing_optional_package_names_its_extra(module, monkeypatch):
    extra = OPTIONAL[module][0]
    assert extra in _extras(), f"{module}'s hint names the extra {extra!r}, which pyproject.toml lacks"
    monkeypatch.setitem(sys.modules, module, None)  # as if it were not installed
    with pytest.raises(ModuleNotFoundError, match=rf"pip install -c constraints.txt 'pgpe_rl\[{extra}\]'"):
        require(module)


def test_the_test_extra_installs_every_optional_package():
    with open(os.path.join(REPO, "pyproject.toml"), "rb") as f:
        test = tomllib.load(f)["project"]["optional-dependencies"]["test"]
    pulled = {e.strip() for spec in test if spec.startswith("pgpe_rl[") for e in spec[8:-1].split(",")}
    for module, (extra, _) in OPTIONAL.items():
        assert extra in pulled, f"CI would not test {module}: the test extra does not pull pgpe_rl[{extra}]"


def test_ray_collection_without_ray_says_how_to_install_it(monkeypatch):
    from pgpe_rl.collectors.parallel import _RayActors

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ModuleNotFoundError, match=r"collector=ray.*pip install -c constraints.txt 'pgpe_rl\[ray\]'"):
        _RayActors([], address=None, cpus_per_worker=1.0)


def test_present_packages_import():
    assert require("ray").__name__ == "ray"
    assert "Gymnasium" in install_hint("gymnasium")


@pytest.mark.parametrize("launcher, module", [("joblib", "hydra_plugins.hydra_joblib_launcher"),
                                              ("slurm", "hydra_plugins.hydra_submitit_launcher")])
def test_a_launcher_without_its_plugin_names_the_extra(launcher, module, monkeypatch):
    from pgpe_rl._optional import check_launcher

    check_launcher(["-m", f"hydra/launcher={launcher}", "seed=0,1"])  # installed: nothing to say
    monkeypatch.setitem(sys.modules, module, None)
    with pytest.raises(ModuleNotFoundError, match=r"pip install -c constraints.txt 'pgpe_rl\[launchers\]'"):
        check_launcher(["-m", f"hydra/launcher={launcher}", "seed=0,1"])
    check_launcher(["-m", "seed=0,1"])  # no launcher asked for


def test_pgpe_train_with_a_missing_launcher_plugin_exits_with_the_hint(monkeypatch, capsys, tmp_path):
    from pgpe_rl.train import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(sys.modules, "hydra_plugins.hydra_joblib_launcher", None)
    monkeypatch.setattr(sys, "argv", ["pgpe-train", "-m", "hydra/launcher=joblib", "seed=0,1"])
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code == 1
    assert "pip install -c constraints.txt 'pgpe_rl[launchers]'" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # nothing written
