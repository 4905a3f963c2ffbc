"""Shared fixtures. Every random test uses an explicitly seeded generator."""

from __future__ import annotations

import os

# Before any test module imports torchrl (which imports mujoco, which reads MUJOCO_GL once):
# offscreen EGL rendering on machines without a display (pgpe_rl/__init__.py does the same).
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch


@pytest.fixture
def gen():
    """A fresh, fixed-seed CPU generator per test."""
    return torch.Generator().manual_seed(20261213)


def standard_error_check(samples: torch.Tensor, truth: torch.Tensor, k: float = 4.0) -> tuple[torch.Tensor, torch.Tensor]:
    """|mean − truth| / SE for i.i.d. samples on dim 0 (returns (z-scores, SE))."""
    m = samples.shape[0]
    se = samples.std(0) / m**0.5
    return (samples.mean(0) - truth).abs() / se, se
