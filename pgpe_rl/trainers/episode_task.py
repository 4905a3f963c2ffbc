"""The collections of a run on a task whose episodes may end early (``env.name=gym``).

The thesis' tasks run in the fused loop of fixed-length episodes
(:func:`pgpe_rl.collectors.collect_linear`); a Gymnasium task is collected by TorchRL's own
collector (:class:`pgpe_rl.collectors.EpisodeCollector`), one slot per episode, each slot retired
when its episode ends. This piece owns what that path adds to a run: the two collectors
(training, evaluation), the policy that looks up each slot's θ, the optional observation
normaliser shared by both, and its state in the checkpoint.

Randomness stays counter-based, as in the rest of the loop: before each collection the env is
seeded from (seed, stream, iteration), so a resumed run draws exactly what the uninterrupted run
drew (the normaliser's statistics travel in the checkpoint).
"""

from __future__ import annotations

from typing import Any

import torch
from omegaconf import DictConfig

from pgpe_rl._seeding import derive_seed

__all__ = ["EpisodeTaskCollection", "eval_round"]


def eval_round(per_trial: int, cap: int) -> int:
    """Episodes per trial in one evaluation round: the largest divisor of ``per_trial`` that is at
    most ``cap`` (the training batch's N), so that the evaluation env has no more slots than the
    training env (2E = 200 MuJoCo envs per trial took 2 GB at E = 100; now 20 rounds of 10)."""
    return max(c for c in range(1, min(per_trial, cap) + 1) if per_trial % c == 0)


class EpisodeTaskCollection:
    """Training and evaluation collections of ``env.name=gym`` for the PGPE family.

    Args:
        cfg: the run's config (``env``, ``trials``, ``episodes``, ``eval_episodes``, ``seed``).
        train_env: the env of M·N slots (:func:`pgpe_rl.train.build_env`).
        eval_env: the env of M·c slots, c = :func:`eval_round` (2E, N): the evaluation's 2E
            episodes per trial run in 2E/c rounds.
        features: φ.
        inner_policy: a function ``k → θ-policy`` (``LinearPolicy`` / ``MLPPolicy`` over φ).
    """

    def __init__(self, cfg: DictConfig, train_env, eval_env, features: torch.nn.Module, inner_policy) -> None:
        from pgpe_rl.collectors import EpisodeCollector, episode_policy

        e = cfg.env
        self.cfg = cfg
        self.m, self.n, self.e = cfg.trials, cfg.episodes, cfg.eval_episodes
        k = int(train_env.full_action_spec["action"].shape[-1])
        self.policy = episode_policy(
            train_env, features, self.m * self.n, normalize_obs=e.normalize_obs, trials=self.m,
            clip_actions=e.clip_actions, policy=inner_policy(k),
        )
        # the evaluation applies the training map (the same normaliser module) and never updates it
        self.round = eval_round(2 * self.e, self.n)
        if tuple(eval_env.batch_size) != (self.m * self.round,):
            raise ValueError(f"the evaluation env must have M·c = {self.m * self.round} slots; got {tuple(eval_env.batch_size)}")
        self.eval_policy = episode_policy(
            eval_env, features, self.m * self.round, normalizer=self.policy.normalizer,
            clip_actions=e.clip_actions, policy=inner_policy(k),
        )
        self.train_env, self.eval_env = train_env, eval_env
        self.train = EpisodeCollector(train_env, self.policy, horizon=e.horizon)
        self.eval = EpisodeCollector(eval_env, self.eval_policy, horizon=e.horizon)

    @property
    def normalizer(self):
        """The observation normaliser (``env.normalize_obs``), or ``None``."""
        return self.policy.normalizer

    def param_dim(self) -> int:
        return self.policy.param_dim

    def collect(self, theta: torch.Tensor, it: int, *, eta: torch.Tensor, tau: torch.Tensor):
        """One episode per θ ``[M, N, d]`` of iteration ``it``; adds its states to the normaliser's
        running statistics (the map applied changes only at :meth:`refresh`)."""
        c = self.cfg
        self.train_env.set_seed(derive_seed(c.seed, "env", it))
        return self.train.collect(theta, gamma=c.env.gamma, iteration=it, eta=eta, tau=tau)

    def evaluate(self, both: torch.Tensor, it: int) -> torch.Tensor:
        """The returns ``[M, 2E]`` of θ ``[M, 2E, d]`` on fresh episodes, under the current map, in
        rounds of c episodes per trial (round r's envs seeded from stream ``eval_env/r``)."""
        c = self.cfg
        out = []
        for r, start in enumerate(range(0, both.shape[-2], self.round)):
            self.eval_env.set_seed(derive_seed(c.seed, f"eval_env/{r}", it))
            part = both[..., start : start + self.round, :]
            out.append(self.eval.collect(part, gamma=c.env.gamma, iteration=it, update_normalizer=False).returns)
        return torch.cat(out, -1)

    def refresh(self) -> torch.Tensor | None:
        """After the step: apply the normaliser's running statistics; returns how far each trial's
        map moved ``[M]`` (``None`` without a normaliser). The caller empties the store when it
        moved more than ``env.normalizer_clear_shift`` (``docs/gym.md``: records taken under
        another map mean another policy for the same θ)."""
        if self.normalizer is None:
            return None
        return self.normalizer.refresh()

    def state_dict(self) -> dict[str, Any]:
        return {} if self.normalizer is None else {"normalizer": dict(self.normalizer.state_dict())}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if self.normalizer is not None:
            if "normalizer" not in state:
                raise KeyError("the checkpoint has no observation normaliser state (env.normalize_obs=true)")
            self.normalizer.load_state_dict(state["normalizer"])

    def close(self) -> None:
        self.train.shutdown()
        self.eval.shutdown()
