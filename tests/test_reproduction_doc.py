"""REPRODUCTION.md is the assembly of docs/reproduction/, covers every recipe, and its links resolve."""

from __future__ import annotations

import importlib.util
import os
import re

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _builder():
    spec = importlib.util.spec_from_file_location("build_reproduction", os.path.join(REPO, "scripts", "build_reproduction.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_reproduction_md_is_up_to_date():
    with open(os.path.join(REPO, "REPRODUCTION.md")) as f:
        assert f.read() == _builder().build(), "REPRODUCTION.md is stale: run python scripts/build_reproduction.py"


def test_every_recipe_has_a_section_and_every_section_a_recipe():
    recipes = {f[:-3] for f in os.listdir(os.path.join(REPO, "recipes")) if f.endswith(".py")} - {"train", "reproduce_all"}
    assert set(_builder().ORDER) == recipes


def test_every_link_and_figure_exists():
    with open(os.path.join(REPO, "REPRODUCTION.md")) as f:
        text = f.read()
    targets = set(re.findall(r"\]\(((?:docs|recipes|scripts|configs)/[^)#\s]+)\)", text))
    assert any(t.endswith(".png") for t in targets)
    missing = sorted(t for t in targets if not os.path.exists(os.path.join(REPO, t)))
    assert not missing, f"REPRODUCTION.md links to missing files: {missing}"
