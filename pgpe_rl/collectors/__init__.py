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
    gaussian_batch,
    linear_batch,
    rollout_fixed_horizon,
)
from pgpe_rl.collectors.parallel import (
    CollectionKind,
    ShardedCollector,
    ShardPlan,
    WorkerDiedError,
)

__all__ = [
    "CollectionKind",
    "Engine",
    "EpisodeBatch",
    "NonFiniteRolloutError",
    "ShardPlan",
    "ShardedCollector",
    "WorkerDiedError",
    "check_finite_rollout",
    "collect_gaussian",
    "collect_linear",
    "discounted_return",
    "gaussian_batch",
    "linear_batch",
    "rollout_fixed_horizon",
]
