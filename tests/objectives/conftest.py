"""Fixtures shared by the loss-module tests."""

from __future__ import annotations

import pytest


@pytest.fixture
def fused_calls(monkeypatch):
    """A list that grows by one each time ``PGPELoss`` runs the fused kernel: its compiled
    whole-records call where that takes the records (``compiled_whole`` returns a result), else
    ``fused_iw_pgpe_ob``."""
    import pgpe_rl.objectives.pgpe as module

    calls = []
    real, real_compiled = module.fused_iw_pgpe_ob, module.compiled_whole

    def spy(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    def spy_compiled(*args, **kwargs):
        out = real_compiled(*args, **kwargs)
        if out is not None:
            calls.append(1)
        return out

    monkeypatch.setattr(module, "fused_iw_pgpe_ob", spy)
    monkeypatch.setattr(module, "compiled_whole", spy_compiled)
    return calls
