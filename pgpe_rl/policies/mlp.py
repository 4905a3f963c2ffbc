"""A small MLP policy with one weight vector per parallel episode (PGPE over flattened weights).

The thesis uses linear policies (Eq. 2.3); PGPE itself only needs a deterministic policy with
parameters θ, so an MLP works the same way: θₙ holds all weights and biases of episode n's
network, flattened layer by layer (W row-major ``[in, out]``, then b ``[out]``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

__all__ = ["MLPPolicy"]


class MLPPolicy(TensorDictModuleBase):
    """a = s·tanh(Wₒ h + bₒ), h = tanh(W h' + b) …, h₀ = φ(s), per episode.

    Args:
        feature_map: φ (with ``out_features``).
        hidden: hidden layer sizes, e.g. ``[16]``.
        action_dim: k.
        action_scale: s, the bound of the tanh output.
    """

    def __init__(
        self,
        feature_map: nn.Module,
        hidden: Sequence[int],
        *,
        action_dim: int = 1,
        action_scale: float = 1.0,
        observation_key: str = "observation",
        action_key: str = "action",
    ) -> None:
        super().__init__()
        if not hidden or any(h < 1 for h in hidden):
            raise ValueError(f"hidden must list positive layer sizes; got {list(hidden)}")
        if action_dim < 1 or not action_scale > 0:
            raise ValueError(f"need action_dim ≥ 1 and action_scale > 0; got {action_dim}, {action_scale}")
        self.feature_map = feature_map
        sizes = [int(feature_map.out_features), *map(int, hidden), int(action_dim)]
        self.layer_sizes = list(zip(sizes[:-1], sizes[1:]))
        self.action_dim = int(action_dim)
        self.action_scale = float(action_scale)
        self.observation_key, self.action_key = observation_key, action_key
        self.in_keys, self.out_keys = [observation_key], [action_key]
        self._layers: list[tuple[torch.Tensor, torch.Tensor]] | None = None

    @property
    def param_dim(self) -> int:
        """d = Σ (in·out + out) over the layers."""
        return sum(i * o + o for i, o in self.layer_sizes)

    def set_theta(self, theta: torch.Tensor) -> None:
        """Use θ ``[N, d]`` from the next step on (row n drives episode n)."""
        if theta.ndim != 2 or theta.shape[-1] != self.param_dim:
            raise ValueError(f"theta must have shape [N, {self.param_dim}]; got {tuple(theta.shape)}")
        layers, offset, n = [], 0, theta.shape[0]
        theta = theta.detach()
        for i, o in self.layer_sizes:
            w = theta[:, offset : offset + i * o].reshape(n, i, o)
            offset += i * o
            b = theta[:, offset : offset + o]
            offset += o
            layers.append((w, b))
        self._layers = layers

    def act(self, observation: torch.Tensor) -> Mapping[str, torch.Tensor]:
        if self._layers is None:
            raise RuntimeError("MLPPolicy has no theta: call set_theta(theta) first")
        h = self.feature_map(observation)
        for j, (w, b) in enumerate(self._layers):
            h = torch.baddbmm(b.to(h.dtype).unsqueeze(1), h.unsqueeze(1), w.to(h.dtype)).squeeze(1)
            h = torch.tanh(h)
            if j == len(self._layers) - 1:
                h = self.action_scale * h
        return {self.action_key: h}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key, value in self.act(tensordict.get(self.observation_key)).items():
            tensordict.set(key, value)
        return tensordict
