"""A running observation normaliser s ↦ (s − μ)/σ, frozen between refreshes (ARS V2, evotorch).

Mania et al.'s ARS V2 and evotorch's ``observation_normalization`` feed the linear policy the
observation standardised by the mean and standard deviation of every state collected so far; the
statistics are updated from each iteration's states and stay fixed while an iteration runs.
:class:`ObservationNormalizer` keeps

* the *running* statistics (count, mean, sum of squared deviations), accumulated from the states
  of the collected episodes by :meth:`~ObservationNormalizer.update` (Chan et al.'s pairwise
  combination, in float64, so the order of the batches changes only the last bits);
* the *applied* statistics ``loc``, ``scale`` that :meth:`~ObservationNormalizer.forward` uses,
  copied from the running ones only by :meth:`~ObservationNormalizer.refresh`. So a collection,
  and the evaluation after it, apply the same map whatever ``update`` saw meanwhile.

All five are buffers: they travel with ``state_dict`` (checkpoints) and with a TorchRL
collector's weight synchronisation (the policy that holds the normaliser).

Why not torchrl's transforms: ``VecNorm`` updates its statistics inside every env step (they
move within an episode, and an evaluation would move them too) and ``ObservationNorm`` holds
fixed ``loc``/``scale`` only; this is the latter's map with the former's statistics, updated
from the valid frames of whole episodes (``mask``), at the caller's pace.

What a moving normaliser does to importance-weighted reuse is in ``docs/gym.md``.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["ObservationNormalizer"]


class ObservationNormalizer(nn.Module):
    """(s − loc)/scale per coordinate, with loc, scale refreshed from running statistics.

    Before the first :meth:`refresh` (or with no states seen) the map is the identity.

    Args:
        obs_dim: o, the observation's last dimension.
        min_var: a coordinate whose running variance is at most this keeps scale 1 (a constant
            coordinate is only centred; nothing divides by a zero σ).
        clip: if given, the normalised observation is clamped to [−clip, clip] (evotorch's
            option); ``None``: no clamp.
    """

    def __init__(self, obs_dim: int, *, min_var: float = 1e-8, clip: float | None = None) -> None:
        super().__init__()
        if isinstance(obs_dim, bool) or not isinstance(obs_dim, int) or obs_dim < 1:
            raise ValueError(f"obs_dim must be a positive int; got {obs_dim!r}")
        if not min_var >= 0.0:
            raise ValueError(f"min_var must be >= 0; got {min_var!r}")
        if clip is not None and not clip > 0.0:
            raise ValueError(f"clip must be > 0 or None; got {clip!r}")
        self.obs_dim = obs_dim
        self.min_var = float(min_var)
        self.clip = None if clip is None else float(clip)
        f64 = torch.float64
        self.register_buffer("count", torch.zeros((), dtype=f64))
        self.register_buffer("mean", torch.zeros(obs_dim, dtype=f64))
        self.register_buffer("m2", torch.zeros(obs_dim, dtype=f64))
        self.register_buffer("loc", torch.zeros(obs_dim, dtype=f64))
        self.register_buffer("scale", torch.ones(obs_dim, dtype=f64))

    @property
    def var(self) -> torch.Tensor:
        """The running (population) variance, ``[o]`` (zeros before any state)."""
        return self.m2 / self.count.clamp_min(1.0)

    @torch.no_grad()
    def update(self, observations: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Add the states ``observations[mask]`` (``[..., o]``, ``mask`` ``[...]`` bool) to the
        running statistics; ``loc``/``scale`` do not change until :meth:`refresh`."""
        if observations.shape[-1] != self.obs_dim:
            raise ValueError(f"observations must end in {self.obs_dim}; got {tuple(observations.shape)}")
        x = observations.reshape(-1, self.obs_dim).to(torch.float64)
        if mask is not None:
            if mask.shape != observations.shape[:-1] or mask.dtype != torch.bool:
                raise ValueError(
                    f"mask must be bool of shape {tuple(observations.shape[:-1])}; got "
                    f"{mask.dtype} {tuple(mask.shape)}"
                )
            x = x[mask.reshape(-1)]
        if x.shape[0] == 0:
            return
        if not bool(torch.isfinite(x).all()):
            raise ValueError("observations passed to the normaliser contain NaN or inf")
        n_b = float(x.shape[0])
        mean_b = x.mean(0)
        m2_b = (x - mean_b).square().sum(0)
        total = self.count + n_b
        delta = mean_b - self.mean
        self.mean.add_(delta * (n_b / total))
        self.m2.add_(m2_b + delta.square() * (self.count * n_b / total))
        self.count.copy_(total)

    @torch.no_grad()
    def refresh(self) -> float:
        """Apply the running statistics; returns how far the map moved: max over coordinates of
        |Δloc|/scale_old + |log(scale_new/scale_old)| (0 when nothing changed)."""
        if float(self.count) == 0.0:
            return 0.0
        var = self.var
        new_scale = torch.where(var > self.min_var, var.sqrt(), torch.ones_like(var))
        moved = ((self.mean - self.loc).abs() / self.scale + (new_scale / self.scale).log().abs()).max()
        self.loc.copy_(self.mean)
        self.scale.copy_(new_scale)
        return float(moved)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if observation.shape[-1] != self.obs_dim:
            raise ValueError(f"observation must end in {self.obs_dim}; got {tuple(observation.shape)}")
        out = (observation - self.loc.to(observation.dtype)) / self.scale.to(observation.dtype)
        if self.clip is not None:
            out = out.clamp(-self.clip, self.clip)
        return out

    def extra_repr(self) -> str:
        return f"obs_dim={self.obs_dim}, count={int(self.count)}, min_var={self.min_var}, clip={self.clip}"
