"""θ-per-episode collection of fixed-length episodes (``docs/DESIGN.md``)."""

from __future__ import annotations

from pgpe_rl.collectors.episodes import (
    Engine,
    EpisodeBatch,
    NonFiniteRolloutError,
    check_finite_rollout,
    collect_gaussian,
    collect_linear,
    discounted_return,
    rollout_fixed_horizon,
)

__all__ = [
    "Engine",
    "EpisodeBatch",
    "NonFiniteRolloutError",
    "check_finite_rollout",
    "collect_gaussian",
    "collect_linear",
    "discounted_return",
    "rollout_fixed_horizon",
]
