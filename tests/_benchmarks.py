"""Load a script of benchmarks/ as a module (the scripts are not a package)."""

from __future__ import annotations

import importlib.util
import os
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_benchmark(name: str, alias: str):
    """``benchmarks/<name>.py`` imported under the module name ``alias``."""
    spec = importlib.util.spec_from_file_location(alias, os.path.join(REPO, "benchmarks", f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[alias] = mod
    spec.loader.exec_module(mod)
    return mod
