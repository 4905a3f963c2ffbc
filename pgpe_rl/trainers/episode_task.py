"""The collections of a run on a task whose episodes may end early (``env.name=gym`` or ``torchrl``).

The thesis' tasks run in the fused loop of fixed-length episodes
(:func:`pgpe_rl.collectors.collect_linear`); a Gymnasium task is collected by TorchRL's own
collector (:class:`pgpe_rl.collectors.EpisodeCollector`), one slot per episode, each slot retired
when its episode ends. This piece owns what that path adds to a run: the two collectors
(training, evaluation), the policy that looks up each slot's θ, the optional observation
normaliser shared by both, and its state in the checkpoint.

Randomness stays counter-based, as in the rest of the loop: before each collection the env is
seeded from (seed, stream, iteration), so a resumed run draws exactly what the uninterrupted run
drew (the normaliser's statistics travel in the checkpoint).

Where the episodes run (``collector.*``): ``workers=1`` (the default) in this process, by
TorchRL's ``Collector`` over one in-process vectorised env; ``workers=K`` by TorchRL's
``MultiSyncCollector``, K processes of E/K slots each; ``backend=ray`` by TorchRL's
``RayCollector``, K Ray actors (``ray_address``; ``ray_cpus_per_worker`` for the training's, 0 for
the evaluation's, which never run at the same time). Each worker builds its own env from the
config (``env_factory``) with slot indices offset by its share, and every worker gets the same
seed per collection, so a run's bits do not depend on ``workers`` or ``backend``
(``tests/training/test_gym_runs.py``).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from omegaconf import DictConfig

from pgpe_rl._seeding import derive_seed

__all__ = ["EpisodeTaskCollection", "action_scaled_tau0", "eval_round", "remote_collection"]


def action_scaled_tau0(fraction: float, low: torch.Tensor | None, high: torch.Tensor | None, ell: int,
                       fallback: float, floor: float) -> torch.Tensor:
    """τ₀ ``[ℓ·k]`` float64 of the linear policy a = Θᵀφ(s), Θ row-major ``[ℓ, k]`` (not in the thesis).

    With ℓ features of about unit scale (normalised observations and a bias), a perturbation of
    Θ's column j of scale τ moves action j by about τ√ℓ. τ₀ = c·h_j/√ℓ, h_j = (high_j − low_j)/2,
    so that every action's perturbation spreads over the fraction c of its half-range, in any
    action unit and for any number of features (HalfCheetah's ℓ = 18 and Ant's 106 alike), and at
    least ``floor``. An action without two finite bounds keeps ``fallback`` for its column.

    Args:
        fraction: c > 0. low, high: ``[k]`` bounds, or None (no bounds: ``fallback`` everywhere).
        ell: ℓ. fallback: the scalar τ₀ otherwise used. floor: the run's τ floor.
    """
    if low is None or high is None:
        raise ValueError("action_scaled_tau0 needs the action's bounds (low, high)")
    low, high = low.to(torch.float64), high.to(torch.float64)
    half = (high - low) / 2.0
    bounded = torch.isfinite(low) & torch.isfinite(high) & (half > 0)
    per_action = torch.where(bounded, float(fraction) * half / math.sqrt(int(ell)), torch.full_like(half, float(fallback)))
    return per_action.clamp_min(float(floor)).repeat(int(ell))


def eval_round(per_trial: int, cap: int) -> int:
    """Episodes per trial in one evaluation round: the largest divisor of ``per_trial`` that is at
    most ``cap`` (the training batch's N), so that the evaluation env has no more slots than the
    training env (2E = 200 MuJoCo envs per trial took 2 GB at E = 100; now 20 rounds of 10)."""
    return max(c for c in range(1, min(per_trial, cap) + 1) if per_trial % c == 0)


def _env_seed(base: int, stream: str, it: int) -> int:
    """The collection's env seed: the top 32 bits of :func:`derive_seed`'s 63 (a TorchRL worker
    also seeds numpy's global generator with it, which takes < 2³²)."""
    return derive_seed(base, stream, it) >> 31


def remote_collection(cfg: DictConfig) -> bool:
    """True when the episodes run outside this process: ``collector.workers`` > 1 or
    ``collector.backend=ray``."""
    return cfg.collector.workers > 1 or str(cfg.collector.backend) == "ray"


class EpisodeTaskCollection:
    """Training and evaluation collections of ``env.name=gym`` or ``torchrl``: the PGPE family's
    (θ per episode) or, with ``gaussian``, the REINFORCE family's gradient methods.

    Args:
        cfg: the run's config (``env``, ``trials``, ``episodes``, ``eval_episodes``, ``seed``,
            ``collector``).
        train_env: the env of M·N slots (:func:`pgpe_rl.train.build_env`); with workers
            (:func:`remote_collection`) any env of the task, read for its specs only.
        eval_env: the env of M·c slots, c = :func:`eval_round` (2E, N): the evaluation's 2E
            episodes per trial run in 2E/c rounds; with workers, read for its specs only.
        features: φ.
        inner_policy: a function ``k → θ-policy`` (``LinearPolicy`` / ``MLPPolicy`` over φ).
        env_factory: with workers, ``env_factory(num_envs, first_index=i)`` builds a worker's env
            (picklable: :func:`pgpe_rl.train.build_env`'s partial).
        gaussian: the REINFORCE family: the episodes run the Gaussian policy a ~ N(Mᵀφ(s), σ²)
            (θ = M row-major; ``inner_policy`` must write φ as ``"features"``), on the same
            workers as PGPE's (the noise table travels with the weights).
    """

    def __init__(self, cfg: DictConfig, train_env, eval_env, features: torch.nn.Module, inner_policy,
                 env_factory=None, gaussian: bool = False) -> None:
        from pgpe_rl.collectors import EpisodeCollector, episode_policy

        e, col = cfg.env, cfg.collector
        self.cfg = cfg
        self.m, self.n, self.e = cfg.trials, cfg.episodes, cfg.eval_episodes
        remote = remote_collection(cfg)
        k = int(train_env.full_action_spec["action"].shape[-1])
        self.policy = episode_policy(
            train_env, features, self.m * self.n, normalize_obs=e.normalize_obs, trials=self.m,
            clip_actions=e.clip_actions, policy=inner_policy(k), gaussian=gaussian,
        )
        # the evaluation applies the training map (the same normaliser module) and never updates it
        self.round = eval_round(2 * self.e, self.n)
        if not remote and tuple(eval_env.batch_size) != (self.m * self.round,):
            raise ValueError(f"the evaluation env must have M·c = {self.m * self.round} slots; got {tuple(eval_env.batch_size)}")
        self.eval_policy = episode_policy(
            eval_env, features, self.m * self.round, normalizer=self.policy.normalizer,
            clip_actions=e.clip_actions, policy=inner_policy(k), gaussian=gaussian,
        )
        self.train_env, self.eval_env = train_env, eval_env
        if remote:
            if env_factory is None:
                raise ValueError("collector.workers > 1 or collector.backend=ray needs an env_factory")
            def opts(cpus: float) -> dict[str, Any]:
                out: dict[str, Any] = {"workers": col.workers, "backend": str(col.backend)}
                if str(col.backend) == "ray":
                    init = {"address": col.ray_address, "logging_level": "WARNING"}
                    if col.ray_address is None:
                        init["include_dashboard"] = False
                    out["ray_options"] = {"ray_init_config": init, "remote_configs": {"num_cpus": cpus, "num_gpus": 0}}
                return out

            self.train = EpisodeCollector(env_factory, self.policy, horizon=e.horizon, **opts(col.ray_cpus_per_worker))
            # The evaluation's Ray actors reserve no CPU: they never run while the training's do,
            # and a cluster sized for K training actors would otherwise wait forever for K more.
            self.eval = EpisodeCollector(env_factory, self.eval_policy, horizon=e.horizon, **opts(0))
        else:
            self.train = EpisodeCollector(train_env, self.policy, horizon=e.horizon)
            self.eval = EpisodeCollector(eval_env, self.eval_policy, horizon=e.horizon)

    @property
    def normalizer(self):
        """The observation normaliser (``env.normalize_obs``), or ``None``."""
        return self.policy.normalizer

    def param_dim(self) -> int:
        return self.policy.param_dim

    def _guard(self, it: int, what: str, fn):
        """``fn()``, with a worker process of TorchRL's multi-process collector that died (killed,
        out of memory) reported as :class:`~pgpe_rl.collectors.WorkerDiedError` naming the iteration
        and how to go on. These collectors are not rerun (``collector.retries`` applies to the
        thesis' tasks' workers, docs/scaling_out.md); before session 44 the run stopped with
        TorchRL's "At least one process failed" only (an outside probe)."""
        try:
            return fn()
        except RuntimeError as err:
            if "process failed" not in str(err) and "exited" not in str(err):
                raise
            from pgpe_rl.collectors import WorkerDiedError

            raise WorkerDiedError(
                f"a worker of the {what} of iteration {it} died ({err}); env=gym's and env=torchrl's collection by "
                "TorchRL's collectors is not rerun on fresh workers (collector.retries applies to the thesis' tasks): "
                "the last checkpoint holds whole iterations, and pgpe-train resume=<run dir> goes on from it, bit for bit"
            ) from err

    def collect(self, theta: torch.Tensor, it: int, *, eta: torch.Tensor, tau: torch.Tensor):
        """One episode per θ ``[M, N, d]`` of iteration ``it``; adds its states to the normaliser's
        running statistics (the map applied changes only at :meth:`refresh`)."""
        c = self.cfg

        def run():
            self.train.set_seed(_env_seed(c.seed, "env", it))
            return self.train.collect(theta, gamma=c.env.gamma, iteration=it, eta=eta, tau=tau)

        return self._guard(it, "collection", run)

    def collect_gaussian(self, mu: torch.Tensor, sigma: torch.Tensor, it: int, generator: torch.Generator):
        """The REINFORCE family's N episodes per trial of iteration ``it`` under (M ``[M, ℓ, k]``,
        σ ``[M, k]``), the action noise from ``generator``; the records of
        :func:`~pgpe_rl.collectors.gaussian_episode_batch`. The normaliser as :meth:`collect`."""
        c = self.cfg
        theta = mu.detach().flatten(-2).unsqueeze(-2).expand(self.m, self.n, -1)
        self.policy.set_noise(sigma.detach().repeat_interleave(self.n, 0), generator)

        def run():
            self.train.set_seed(_env_seed(c.seed, "env", it))
            return self.train.collect(theta, gamma=c.env.gamma, iteration=it, gaussian=(mu.detach(), sigma.detach()))

        return self._guard(it, "collection", run)

    def evaluate(self, both: torch.Tensor, it: int, sigma: torch.Tensor | None = None,
                 generator: torch.Generator | None = None) -> torch.Tensor:
        """The returns ``[M, 2E]`` of θ ``[M, 2E, d]`` on fresh episodes, under the current map, in
        rounds of c episodes per trial (round r's envs seeded from stream ``eval_env/r``). With
        ``sigma`` ``[M, k]`` (the REINFORCE family) the first E episodes of each trial run the
        Gaussian policy, their noise from ``generator``, and the last E its mean action."""
        c = self.cfg
        out = []
        for r, start in enumerate(range(0, both.shape[-2], self.round)):
            self._guard(it, "evaluation", lambda r=r: self.eval.set_seed(_env_seed(c.seed, f"eval_env/{r}", it)))
            part = both[..., start : start + self.round, :]
            if sigma is not None:  # σ where the episode's index is below E, 0 (the mean action) after
                noisy = (torch.arange(start, start + part.shape[-2]) < self.e).to(sigma.dtype)
                slot_sigma = sigma.detach().unsqueeze(-2) * noisy.unsqueeze(-1)  # [M, c, k]
                self.eval_policy.set_noise(slot_sigma.reshape(-1, sigma.shape[-1]), generator)
            out.append(self._guard(it, "evaluation", lambda part=part: self.eval.collect(part, gamma=c.env.gamma, iteration=it,
                                                                                          update_normalizer=False)).returns)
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
