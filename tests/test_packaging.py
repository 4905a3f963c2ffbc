"""The package list in pyproject.toml is explicit (configs/ ships as pgpe_rl.configs): it must
name every subpackage, and the installed package must find its Hydra configs."""

from __future__ import annotations

import importlib.resources
import os
import tomllib

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_every_subpackage_is_listed():
    with open(os.path.join(REPO, "pyproject.toml"), "rb") as f:
        listed = set(tomllib.load(f)["tool"]["setuptools"]["packages"])
    found = {"pgpe_rl.configs"}
    for root, _, files in os.walk(os.path.join(REPO, "pgpe_rl")):
        if "__init__.py" in files and "__pycache__" not in root:
            found.add(os.path.relpath(root, REPO).replace(os.sep, "."))
    assert listed == found


def test_configs_are_importable_as_a_package():
    root = importlib.resources.files("pgpe_rl.configs")
    assert (root / "config.yaml").is_file()
    groups = {p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("__")}
    assert {"algo", "env", "experiment", "logger"} <= groups
