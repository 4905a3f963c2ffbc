"""Shared fixtures. Every random test uses an explicitly seeded generator."""

from __future__ import annotations

import os
import time

# Before any test module imports torchrl (which imports mujoco, which reads MUJOCO_GL once):
# offscreen EGL rendering on machines without a display (pgpe_rl/__init__.py does the same).
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch


@pytest.fixture(params=["torch", "numba"])
def fused_backend(request, monkeypatch):
    """The form of the fused kernel's one pass over chunked records (``_fused.BACKEND``): a test
    module that uses this fixture runs every case under the torch ops and the compiled loop."""
    from pgpe_rl.estimators import _fused

    monkeypatch.setattr(_fused, "BACKEND", request.param)
    return request.param


@pytest.fixture
def gen():
    """A fresh, fixed-seed CPU generator per test."""
    return torch.Generator().manual_seed(20261213)


def standard_error_check(samples: torch.Tensor, truth: torch.Tensor, k: float = 4.0) -> tuple[torch.Tensor, torch.Tensor]:
    """|mean − truth| / SE for i.i.d. samples on dim 0 (returns (z-scores, SE))."""
    m = samples.shape[0]
    se = samples.std(0) / m**0.5
    return (samples.mean(0) - truth).abs() / se, se


@pytest.fixture(scope="session")
def local_ray():
    """One local Ray instance (2 CPUs) for every Ray test; skips them without the ``ray`` extra.

    Its actors import the test package by name (picklable env factories), so the repository goes
    on their path. After ``ray.shutdown()`` no Ray process started here may be left.
    """
    ray = pytest.importorskip("ray", reason="Ray is not installed (the optional extra: pip install 'pgpe_rl[ray]')")
    from tests.collectors._workers import descendants, describe

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    before = descendants()
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=200 * 2**20,
             runtime_env={"env_vars": {"PYTHONPATH": repo}}, logging_level="WARNING")
    yield ray
    ray.shutdown()
    deadline = time.monotonic() + 60.0  # Ray's processes exit asynchronously
    while (left := [p for p in describe(descendants() - before) if "ray" in p.lower()]) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not left, f"Ray processes outlived ray.shutdown(): {left}"
