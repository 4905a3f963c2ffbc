"""Every benchmark script starts as the README runs it (``python benchmarks/<name>.py``).

Run as a script, a benchmark's folder comes first on ``sys.path``, where ``benchmarks/mujoco.py``
shadows the ``mujoco`` package that torchrl imports; ``--help`` gets past every import at module
level. No timing here: the numbers belong to the scripts themselves.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = sorted(f for f in os.listdir(os.path.join(REPO, "benchmarks")) if f.endswith(".py"))


@pytest.mark.parametrize("script", SCRIPTS)
def test_benchmark_script_starts(script, tmp_path):
    p = subprocess.run([sys.executable, os.path.join(REPO, "benchmarks", script), "--help"], cwd=str(tmp_path),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "usage:" in p.stdout
