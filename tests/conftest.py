"""Shared fixtures. Every random test uses an explicitly seeded generator."""

from __future__ import annotations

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
