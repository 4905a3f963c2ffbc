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

With :meth:`EpisodePolicy.set_noise` the policy is REINFORCE's Gaussian policy (§2.3.1) rather
than PGPE's deterministic one: each step draws a ~ N(Θₑᵀφ(s), diag σₑ²), written unclipped as
``"action_sample"`` (the action the score and the likelihood are of) beside the clipped action
applied and φ(s) as ``"features"``. The noise of a step is drawn for all E episodes at once from
the generator given, row e for episode e, so a slot's draws do not depend on which slots are
still running; σₑ = 0 runs episode e's mean action.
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
            and ``"features"`` (the θ-policy must write φ as ``"features"``); the noise is set per
            collection by :meth:`set_noise` (none set: σ = 0).
        observation_key, action_key, index_key: TensorDict keys.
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
        self.observation_key, self.action_key, self.index_key = observation_key, action_key, index_key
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
        self.noise_sigma: torch.Tensor | None = None
        self.noise_generator: torch.Generator | None = None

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

    @torch.no_grad()
    def set_noise(self, sigma: torch.Tensor | None, generator: torch.Generator | None = None) -> None:
        """σ ``[E, k]`` (≥ 0, finite) of the Gaussian action noise and its generator for the next
        collection (module docstring), or ``None``: the deterministic policy. In this process only
        (the collectors' workers are not sent it)."""
        if not self.gaussian:
            raise ValueError("set_noise needs an EpisodePolicy made with gaussian=True")
        if sigma is None:
            self.noise_sigma, self.noise_generator = None, None
            return
        if generator is None:
            raise ValueError("set_noise needs the generator of the action noise")
        k = self.action_low.shape[-1] if self.clip else None
        if sigma.ndim != 2 or sigma.shape[0] != self.num_episodes or (k is not None and sigma.shape[1] != k):
            raise ValueError(f"sigma must have shape [E, k] with E = {self.num_episodes}; got {tuple(sigma.shape)}")
        if not bool(torch.isfinite(sigma).all()) or bool((sigma < 0).any()):
            raise ValueError("sigma must be finite and >= 0")
        self.noise_sigma, self.noise_generator = sigma.to(self.dtype), generator

    def act(self, observation: torch.Tensor, index: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Tensor-level forward: observation ``[n, o]`` and the episode of each row → action."""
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
        if self.noise_sigma is not None:
            noise = torch.randn(self.noise_sigma.shape, generator=self.noise_generator, dtype=self.dtype)
            sigma = self.noise_sigma
            if index is not None:
                noise, sigma = noise.index_select(0, index.reshape(-1)), sigma.index_select(0, index.reshape(-1))
            action = action + sigma * noise
        if self.gaussian:
            extra = {"action_sample": action, "features": out["features"]}
        if self.clip:
            action = torch.minimum(torch.maximum(action, self.action_low), self.action_high)
        return {self.action_key: action.to(self.action_dtype), **extra}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = tensordict.get(self.index_key, None)
        for key, value in self.act(tensordict.get(self.observation_key), index).items():
            tensordict.set(key, value)
        return tensordict
