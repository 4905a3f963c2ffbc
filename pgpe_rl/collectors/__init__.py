"""θ-per-episode collection (``docs/DESIGN.md``): fixed-length episodes of the thesis' tasks
(fused loop or ``env.rollout``, sharded over workers), and episodes of any other TorchRL env,
which may end early, by TorchRL's collectors (:class:`EpisodeCollector`)."""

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
from pgpe_rl.collectors.torchrl_collect import (
    EpisodeCollector,
    EpisodeIndex,
    collect_episodes,
    episode_batch,
    gaussian_episode_batch,
    episode_policy,
)


__all__ = [
    "CollectionKind",
    "Engine",
    "EpisodeBatch",
    "EpisodeCollector",
    "EpisodeIndex",
    "NonFiniteRolloutError",
    "ShardPlan",
    "ShardedCollector",
    "WorkerDiedError",
    "check_finite_rollout",
    "collect_gaussian",
    "collect_episodes",
    "collect_linear",
    "discounted_return",
    "episode_batch",
    "gaussian_episode_batch",
    "episode_policy",
    "gaussian_batch",
    "linear_batch",
    "rollout_fixed_horizon",
]
