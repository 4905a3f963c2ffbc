"""Fixtures shared by the loss-module tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def fused_calls(monkeypatch):
    """A list that grows by one each time ``PGPELoss`` runs the fused kernel."""
    import pgpe_rl.objectives.pgpe as module

    calls = []
    real = module.fused_iw_pgpe_ob

    def spy(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(module, "fused_iw_pgpe_ob", spy)
    return calls
