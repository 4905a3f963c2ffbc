"""The linear deterministic policy of PGPE (Eq. 2.3), one parameter vector per parallel episode.

a = Θₙᵀ φ(s) for episode n, with Θₙ = θₙ reshaped row-major to ``[ℓ, k]`` (``docs/DESIGN.md``),
so that for k = 1 it is θₙᵀ φ(s) (§2.3.3). The features φ are computed here, policy-side, from
``"observation"``.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from pgpe_rl.estimators.scores import policy_mean

__all__ = ["LinearPolicy"]


class LinearPolicy(TensorDictModuleBase):
    """a = Θₙᵀ φ(sₙ) for each of the N parallel episodes (Eq. 2.3).

    Reads ``observation_key`` ``[N, obs_dim]``, writes ``action_key`` ``[N, k]`` (and, if
    ``features_key`` is given, φ(s) ``[N, ℓ]``). θ can be replaced between rollouts with
    :meth:`set_theta`; each rollout then runs entirely with the θ set before it.

    Args:
        feature_map: φ, an ``nn.Module`` with attribute ``out_features`` (ℓ).
        theta: ``[N, ℓ·k]``, or ``None`` to set later.
        action_dim: k.
        observation_key, action_key: TensorDict keys.
        features_key: where to write φ(s), or ``None`` not to write it (PGPE needs only θ and
            the return; writing φ costs N·T·ℓ numbers per rollout).
    """

    def __init__(
        self,
        feature_map: nn.Module,
        theta: torch.Tensor | None = None,
        *,
        action_dim: int = 1,
        observation_key: str = "observation",
        action_key: str = "action",
        features_key: str | None = None,
    ) -> None:
        super().__init__()
        if action_dim < 1:
            raise ValueError(f"action_dim must be >= 1; got {action_dim}")
        self.feature_map = feature_map
        self.num_features = int(feature_map.out_features)
        self.action_dim = int(action_dim)
        self.observation_key = observation_key
        self.action_key = action_key
        self.features_key = features_key
        self.in_keys = [observation_key]
        self.out_keys = [action_key] if features_key is None else [features_key, action_key]
        self._matrix: torch.Tensor | None = None
        if theta is not None:
            self.set_theta(theta)

    @property
    def param_dim(self) -> int:
        """d = ℓ·k."""
        return self.num_features * self.action_dim

    @property
    def theta(self) -> torch.Tensor | None:
        """The current θ, ``[N, d]`` (a view of the stored matrices)."""
        return None if self._matrix is None else self._matrix.flatten(-2)

    def set_theta(self, theta: torch.Tensor) -> None:
        """Use θ ``[N, d]`` from the next step on (row n drives episode n)."""
        if theta.ndim != 2 or theta.shape[-1] != self.param_dim:
            raise ValueError(
                f"theta must have shape [N, d] with d = ℓ·k = {self.num_features}·"
                f"{self.action_dim} = {self.param_dim}; got {tuple(theta.shape)}"
            )
        # [N, ℓ, k], row-major, so that a = φ @ Θₙ.
        self._matrix = theta.detach().reshape(theta.shape[0], self.num_features, self.action_dim)

    def act(self, observation: torch.Tensor) -> Mapping[str, torch.Tensor]:
        """Tensor-level forward: observation ``[N, obs_dim]`` → ``{action, (features)}``."""
        if self._matrix is None:
            raise RuntimeError("LinearPolicy has no theta: call set_theta(theta) first")
        n = self._matrix.shape[0]
        if observation.shape[:-1] != (n,):
            raise ValueError(
                f"observation must have shape [N, obs_dim] with N = {n} (the rows of theta); "
                f"got {tuple(observation.shape)}"
            )
        features = self.feature_map(observation)
        matrix = self._matrix
        if matrix.dtype != features.dtype:
            matrix = matrix.to(features.dtype)
        # policy_mean works on [*B, N, T, ℓ] with mu [*B, ℓ, k]: here *B = (N,), one episode and
        # one step per parameter matrix.
        action = policy_mean(features.view(n, 1, 1, self.num_features), matrix).view(n, self.action_dim)
        if self.features_key is None:
            return {self.action_key: action}
        return {self.features_key: features, self.action_key: action}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key, value in self.act(tensordict.get(self.observation_key)).items():
            tensordict.set(key, value)
        return tensordict
