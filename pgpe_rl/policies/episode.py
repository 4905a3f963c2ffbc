"""θ per episode for TorchRL's collectors: a table of θ, looked up by each env's episode index.

A TorchRL collector calls its policy on the batch of one env step. With one process that batch
is all E episodes, in order; with K worker processes each worker sees its own E/K, and all of
them receive the same policy weights. :class:`EpisodePolicy` therefore holds θ for *every*
episode as a buffer ``theta`` ``[E, d]`` (so the collectors' weight synchronisation ships it
like any weight) and reads, per row, the index of the episode that row belongs to from
``"episode_index"`` (written by :class:`pgpe_rl.collectors.EpisodeIndex` on each worker's env;
absent: the rows are episodes 0..E−1). Episode e then runs with θ[e] for its whole length.

Around the θ-policy (:class:`LinearPolicy` by default, anything with ``param_dim``,
``set_theta`` and ``act`` like it), per step:

1. the observation is cast to the policy's ``dtype`` (Gymnasium's MuJoCo tasks observe in
   float64, its classic-control ones in float32);
2. the optional :class:`pgpe_rl.envs.ObservationNormalizer` is applied (its frozen ``loc`` and
   ``scale``; with B trials, episode e = b·N + n uses trial b's);
3. a = Θₑᵀ φ(s) (Eq. 2.3), clipped to the action bounds if given, cast to the action dtype.

The clip makes the action in the tensordict the action applied: an env that charges a cost on
the action it receives (Gymnasium's MountainCarContinuous charges 0.1·a² on the unclipped a)
charges it on what moved the system.

With ``gaussian=True`` the policy is REINFORCE's Gaussian policy (§2.3.1) rather than PGPE's
deterministic one: step t of episode e takes a = Θₑᵀφ(s) + σₑ ⊙ εₑₜ, written unclipped as
``"action_sample"`` (the action the score and the likelihood are of) beside the clipped action
applied and φ(s) as ``"features"``. The noise is a table ``noise`` ``[E, T, k]`` of σₑ ⊙ εₑₜ,
drawn whole for a collection by :meth:`EpisodePolicy.set_noise` from the generator given, and
looked up by each row's episode and its step t (``"episode_step"``, TorchRL's ``StepCounter`` on
the collector's env; absent: t = 0). A buffer like θ, the table travels to the collectors' worker
processes and Ray actors with the weights, so an episode's actions do not depend on the workers
nor on which slots are still running; σₑ = 0 runs episode e's mean action, and no table set
(zeros) the mean action of every episode.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pgpe_rl.policies.linear import LinearPolicy

__all__ = ["EpisodePolicy"]


class EpisodePolicy(TensorDictModuleBase):
    """One θ per episode, from a table (module docstring).

    Args:
        policy: the θ-policy (a :class:`LinearPolicy` or alike); its ``set_theta`` receives the
            rows of the current batch at every step.
        num_episodes: E, the rows of ``theta``.
        dtype: the policy's floating dtype (θ, features, the action before its final cast).
        normalizer: an :class:`~pgpe_rl.envs.ObservationNormalizer` applied before φ, or ``None``.
        action_low, action_high: ``[k]`` bounds to clip the action to (``None``: no clip).
        action_dtype: dtype of the written action (``None``: ``dtype``).
        gaussian: REINFORCE's Gaussian policy (module docstring): also write ``"action_sample"``
            and ``"features"`` (the θ-policy must write φ as ``"features"`` and have
            ``action_dim``); the noise table is sized by :meth:`allocate_noise` (the
            :class:`~pgpe_rl.collectors.EpisodeCollector` does it, to its horizon) and drawn per
            collection by :meth:`set_noise` (none drawn: σ = 0).
        observation_key, action_key, index_key, step_key: TensorDict keys.
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        num_episodes: int,
        *,
        dtype: torch.dtype = torch.float64,
        normalizer: torch.nn.Module | None = None,
        action_low: torch.Tensor | None = None,
        action_high: torch.Tensor | None = None,
        action_dtype: torch.dtype | None = None,
        gaussian: bool = False,
        observation_key: str = "observation",
        action_key: str = "action",
        index_key: str = "episode_index",
        step_key: str = "episode_step",
    ) -> None:
        super().__init__()
        if isinstance(num_episodes, bool) or not isinstance(num_episodes, int) or num_episodes < 1:
            raise ValueError(f"num_episodes must be a positive int; got {num_episodes!r}")
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be floating; got {dtype}")
        for name in ("param_dim", "set_theta", "act"):
            if not hasattr(policy, name):
                raise TypeError(f"policy must have {name} (like LinearPolicy); {type(policy).__name__} has not")
        self.policy = policy
        self.num_episodes = num_episodes
        self.dtype = dtype
        self.normalizer = normalizer
        if normalizer is not None and num_episodes % normalizer.trials:
            raise ValueError(
                f"the normaliser's {normalizer.trials} trials must divide the {num_episodes} episodes"
            )
        self.action_dtype = dtype if action_dtype is None else action_dtype
        self.observation_key, self.action_key, self.index_key, self.step_key = observation_key, action_key, index_key, step_key
        self.in_keys = [observation_key]
        self.gaussian = bool(gaussian)
        self.out_keys = [action_key, "action_sample", "features"] if gaussian else [action_key]
        self.register_buffer("theta", torch.zeros(num_episodes, int(policy.param_dim), dtype=dtype))
        if (action_low is None) != (action_high is None):
            raise ValueError("give both action_low and action_high, or neither")
        self.clip = action_low is not None
        if self.clip:
            low = torch.as_tensor(action_low, dtype=dtype).reshape(-1)
            high = torch.as_tensor(action_high, dtype=dtype).reshape(-1)
            if low.shape != high.shape or not bool((low <= high).all()):
                raise ValueError(f"need action_low <= action_high of one shape; got {low} and {high}")
            self.register_buffer("action_low", low, persistent=False)
            self.register_buffer("action_high", high, persistent=False)
        if self.gaussian and not hasattr(policy, "action_dim"):
            raise TypeError(f"a gaussian EpisodePolicy needs a θ-policy with action_dim (like LinearPolicy); "
                            f"{type(policy).__name__} has not")
        self.register_buffer("noise", None, persistent=False)  # [E, T, k], sized by allocate_noise

    @classmethod
    def linear(cls, feature_map: torch.nn.Module, action_dim: int, num_episodes: int, **kwargs) -> EpisodePolicy:
        """``EpisodePolicy(LinearPolicy(feature_map, action_dim=action_dim), num_episodes, ...)``."""
        return cls(LinearPolicy(feature_map, action_dim=action_dim), num_episodes, **kwargs)

    @property
    def param_dim(self) -> int:
        return int(self.theta.shape[-1])

    @torch.no_grad()
    def set_theta(self, theta: torch.Tensor) -> None:
        """θ ``[E, d]`` for the next collection (copied in place: workers that share or receive
        this buffer see the new values after the collector's weight update)."""
        if theta.shape != self.theta.shape:
            raise ValueError(
                f"theta must have shape [E, d] = {list(self.theta.shape)}; got {tuple(theta.shape)}"
            )
        if not bool(torch.isfinite(theta).all()):
            raise ValueError("theta contains NaN or inf")
        self.theta.copy_(theta)

    def allocate_noise(self, steps: int) -> None:
        """Size the noise table ``noise`` ``[E, T, k]`` to T = ``steps`` (zeros: the mean action).
        Before a collector ships the policy to its workers (the shipped buffers keep their shape)."""
        if not self.gaussian:
            raise ValueError("allocate_noise needs an EpisodePolicy made with gaussian=True")
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps must be a positive int; got {steps!r}")
        shape = (self.num_episodes, steps, int(self.policy.action_dim))
        if self.noise is None or tuple(self.noise.shape) != shape:
            self.noise = torch.zeros(shape, dtype=self.dtype)

    @torch.no_grad()
    def set_noise(self, sigma: torch.Tensor | None, generator: torch.Generator | None = None) -> None:
        """Draw the noise table of the next collection, σₑ ⊙ εₑₜ with ε ~ N(0, I) ``[E, T, k]`` from
        ``generator`` (module docstring), σ ``[E, k]`` (≥ 0, finite); ``None``: zeros, the
        deterministic policy. Written in place: workers see it at the collector's weight update."""
        if not self.gaussian:
            raise ValueError("set_noise needs an EpisodePolicy made with gaussian=True")
        if self.noise is None:
            raise ValueError("set_noise needs the noise table: build the EpisodeCollector first (it sizes the table to "
                             "its horizon) or call allocate_noise(T)")
        if sigma is None:
            self.noise.zero_()
            return
        if generator is None:
            raise ValueError("set_noise needs the generator of the action noise")
        e, _, k = self.noise.shape
        if sigma.ndim != 2 or tuple(sigma.shape) != (e, k):
            raise ValueError(f"sigma must have shape [E, k] = [{e}, {k}]; got {tuple(sigma.shape)}")
        if not bool(torch.isfinite(sigma).all()) or bool((sigma < 0).any()):
            raise ValueError("sigma must be finite and >= 0")
        eps = torch.randn(self.noise.shape, generator=generator, dtype=self.dtype)
        self.noise.copy_(sigma.to(self.dtype).unsqueeze(-2) * eps)

    def act(self, observation: torch.Tensor, index: torch.Tensor | None = None,
            step: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Tensor-level forward: observation ``[n, o]``, the episode of each row and (gaussian) its
        step t → action; t beyond the table's T (frames a collector cuts off) reads its last row."""
        obs = observation.to(self.dtype)
        if self.normalizer is not None:
            if self.normalizer.trials == 1:
                obs = self.normalizer(obs)
            else:  # episode e = b·N + n belongs to trial b
                episodes = torch.arange(obs.shape[0]) if index is None else index.reshape(-1)
                obs = self.normalizer(obs, episodes // (self.num_episodes // self.normalizer.trials))
        if index is None:
            if obs.shape[0] != self.num_episodes:
                raise ValueError(
                    f"without {self.index_key!r} the batch must hold all {self.num_episodes} "
                    f"episodes; got {tuple(observation.shape)}"
                )
            rows = self.theta
        else:
            rows = self.theta.index_select(0, index.reshape(-1))
        self.policy.set_theta(rows)
        out = dict(self.policy.act(obs))
        action = out[self.action_key] if self.action_key in out else out["action"]
        extra = {}
        if self.gaussian and "features" not in out:
            raise TypeError("a gaussian EpisodePolicy needs a θ-policy that writes 'features' (LinearPolicy(features_key='features'))")
        if self.gaussian:
            if self.noise is not None:
                n = obs.shape[0]
                episodes = torch.arange(n) if index is None else index.reshape(-1)
                t = torch.zeros(n, dtype=torch.int64) if step is None else step.reshape(-1).clamp(max=self.noise.shape[1] - 1)
                action = action + self.noise[episodes, t]
            extra = {"action_sample": action, "features": out["features"]}
        if self.clip:
            action = torch.minimum(torch.maximum(action, self.action_low), self.action_high)
        return {self.action_key: action.to(self.action_dtype), **extra}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = tensordict.get(self.index_key, None)
        step = tensordict.get(self.step_key, None) if self.gaussian else None
        for key, value in self.act(tensordict.get(self.observation_key), index, step).items():
            tensordict.set(key, value)
        return tensordict
