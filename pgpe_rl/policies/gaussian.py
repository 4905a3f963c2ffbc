"""The Gaussian policy of the REINFORCE family (§2.3.1, Eq. 2.2; Eq. 4.3).

π(a|s; M, σ) = N(a; Mᵀφ(s), diag σ²), with one (M, σ) per trial shared by that trial's N
episodes: ``mu`` ``[*B, ℓ, k]``, ``sigma`` ``[*B, k]`` (``docs/DESIGN.md``). Each step also writes
log π(aₜ|sₜ), so that a collector can sum it into the trajectory's log-density under the
behaviour policy.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from pgpe_rl.estimators.scores import policy_log_prob, policy_mean

__all__ = ["GaussianPolicy"]


class GaussianPolicy(TensorDictModuleBase):
    """a ~ N(Mᵀφ(s), diag σ²) per trial, for an env whose batch is the M·N episodes, trial-major.

    The env's flat batch index is i = b·N + n for trial b (row-major over ``*B``) and episode n,
    i.e. the flattening of ``[*B, N]``.

    Reads ``observation_key`` ``[prod(B)·N, obs_dim]``; writes ``features_key`` φ(s) ``[.., ℓ]``,
    ``action_key`` ``[.., k]`` and ``log_prob_key`` log π(a|s) ``[..]`` (summed over the k action
    dimensions, as :func:`~pgpe_rl.estimators.scores.policy_log_prob`).

    Args:
        feature_map: φ, an ``nn.Module`` with attribute ``out_features`` (ℓ).
        mu: ``[*B, ℓ, k]``.
        sigma: ``[*B, k]``, positive.
        generator: source of the action noise (``None``: torch's global RNG). Draws, per step:
            ``randn([*B, N, 1, k])``.
    """

    def __init__(
        self,
        feature_map: nn.Module,
        mu: torch.Tensor,
        sigma: torch.Tensor,
        *,
        generator: torch.Generator | None = None,
        observation_key: str = "observation",
        action_key: str = "action",
        features_key: str = "features",
        log_prob_key: str = "action_log_prob",
    ) -> None:
        super().__init__()
        self.feature_map = feature_map
        self.num_features = int(feature_map.out_features)
        self.generator = generator
        self.observation_key = observation_key
        self.action_key = action_key
        self.features_key = features_key
        self.log_prob_key = log_prob_key
        self.in_keys = [observation_key]
        self.out_keys = [features_key, action_key, log_prob_key]
        self.set_params(mu, sigma)

    def set_params(self, mu: torch.Tensor, sigma: torch.Tensor) -> None:
        """Use (M, σ) from the next step on."""
        if mu.ndim < 2 or mu.shape[-2] != self.num_features:
            raise ValueError(
                f"mu must have shape [*B, ℓ, k] with ℓ = {self.num_features}; got "
                f"{tuple(mu.shape)}"
            )
        if sigma.shape != (*mu.shape[:-2], mu.shape[-1]):
            raise ValueError(
                f"sigma must have shape [*B, k] = {[*mu.shape[:-2], mu.shape[-1]]} for mu of "
                f"shape {tuple(mu.shape)}; got {tuple(sigma.shape)}"
            )
        if not bool((sigma > 0).all()):
            raise ValueError(f"sigma must be > 0 everywhere; got min {sigma.min().item()!r}")
        self.mu = mu.detach()
        self.sigma = sigma.detach()
        self.batch_shape = tuple(mu.shape[:-2])
        self.action_dim = int(mu.shape[-1])

    def act(self, observation: torch.Tensor) -> Mapping[str, torch.Tensor]:
        """Tensor-level forward: observation ``[prod(B)·N, obs_dim]`` → features, action, log π."""
        trials = math.prod(self.batch_shape)
        total = observation.shape[0]
        if observation.ndim != 2 or total % trials:
            raise ValueError(
                f"observation must have shape [prod(B)·N, obs_dim] with prod(B) = {trials} "
                f"trials; got {tuple(observation.shape)}"
            )
        n = total // trials
        features = self.feature_map(observation)
        mu, sigma = self.mu.to(features.dtype), self.sigma.to(features.dtype)
        # [*B, N, T=1, ℓ], the layout of policy_mean/policy_log_prob.
        phi = features.view(*self.batch_shape, n, 1, self.num_features)
        mean = policy_mean(phi, mu)
        noise = torch.randn(
            mean.shape, generator=self.generator, dtype=mean.dtype, device=mean.device
        )
        action = mean + sigma.unsqueeze(-2).unsqueeze(-2) * noise
        log_prob = policy_log_prob(action, phi, mu, sigma)
        return {
            self.features_key: features,
            self.action_key: action.view(total, self.action_dim),
            self.log_prob_key: log_prob.view(total),
        }

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key, value in self.act(tensordict.get(self.observation_key)).items():
            tensordict.set(key, value)
        return tensordict
