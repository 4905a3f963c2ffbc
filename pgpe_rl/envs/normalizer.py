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

Trials (``docs/DESIGN.md``: independent runs in one batch) keep their own statistics:
``trials=B`` gives buffers ``[B, o]``; :meth:`~ObservationNormalizer.update` takes states
``[B, ..., o]`` and :meth:`~ObservationNormalizer.forward` the trial of each row. A shared
normaliser would couple the runs.

Why not torchrl's transforms: ``VecNorm`` updates its statistics inside every env step (they
move within an episode, and an evaluation would move them too) and ``ObservationNorm`` holds
fixed ``loc``/``scale`` only; this is the latter's map with the former's statistics, updated
from the valid frames of whole episodes (``mask``), at the caller's pace.

What a moving normaliser does to importance-weighted reuse is in ``docs/gym.md``.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["ObservationNormalizer", "remap_linear_theta", "remap_linear_tau", "remap_records"]


class ObservationNormalizer(nn.Module):
    """(s − loc)/scale per coordinate, with loc, scale refreshed from running statistics.

    Before the first :meth:`refresh` (or with no states seen) the map is the identity.

    Args:
        obs_dim: o, the observation's last dimension.
        trials: B, independent statistics per trial (buffers ``[B, o]``).
        min_var: a coordinate whose running variance is at most this keeps scale 1 (a constant
            coordinate is only centred; nothing divides by a zero σ).
        clip: if given, the normalised observation is clamped to [−clip, clip] (evotorch's
            option); ``None``: no clamp.
    """

    def __init__(self, obs_dim: int, *, trials: int = 1, min_var: float = 1e-8, clip: float | None = None) -> None:
        super().__init__()
        if isinstance(obs_dim, bool) or not isinstance(obs_dim, int) or obs_dim < 1:
            raise ValueError(f"obs_dim must be a positive int; got {obs_dim!r}")
        if isinstance(trials, bool) or not isinstance(trials, int) or trials < 1:
            raise ValueError(f"trials must be a positive int; got {trials!r}")
        if not min_var >= 0.0:
            raise ValueError(f"min_var must be >= 0; got {min_var!r}")
        if clip is not None and not clip > 0.0:
            raise ValueError(f"clip must be > 0 or None; got {clip!r}")
        self.obs_dim, self.trials = obs_dim, trials
        self.min_var = float(min_var)
        self.clip = None if clip is None else float(clip)
        f64 = torch.float64
        self.register_buffer("count", torch.zeros(trials, dtype=f64))
        self.register_buffer("mean", torch.zeros(trials, obs_dim, dtype=f64))
        self.register_buffer("m2", torch.zeros(trials, obs_dim, dtype=f64))
        self.register_buffer("loc", torch.zeros(trials, obs_dim, dtype=f64))
        self.register_buffer("scale", torch.ones(trials, obs_dim, dtype=f64))

    @property
    def var(self) -> torch.Tensor:
        """The running (population) variance, ``[B, o]`` (zeros before any state)."""
        return self.m2 / self.count.clamp_min(1.0).unsqueeze(-1)

    @torch.no_grad()
    def update(self, observations: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Add the states ``observations[mask]`` to the running statistics; ``loc``/``scale`` do
        not change until :meth:`refresh`.

        Args:
            observations: ``[B, ..., o]`` (any ``[..., o]`` when B = 1).
            mask: bool, ``observations.shape[:-1]``; ``None``: every state.
        """
        if observations.shape[-1] != self.obs_dim:
            raise ValueError(f"observations must end in {self.obs_dim}; got {tuple(observations.shape)}")
        if mask is not None and (mask.shape != observations.shape[:-1] or mask.dtype != torch.bool):
            raise ValueError(
                f"mask must be bool of shape {tuple(observations.shape[:-1])}; got {mask.dtype} {tuple(mask.shape)}"
            )
        if self.trials > 1 and (observations.ndim < 2 or observations.shape[0] != self.trials):
            raise ValueError(
                f"observations must be [B, ..., o] with B = {self.trials} trials; got {tuple(observations.shape)}"
            )
        x = observations.reshape(self.trials, -1, self.obs_dim).to(torch.float64)
        w = (torch.ones(x.shape[:2], dtype=torch.bool) if mask is None else mask.reshape(self.trials, -1)).to(torch.float64)
        if not bool(torch.isfinite(torch.where(w.bool().unsqueeze(-1), x, 0.0)).all()):
            raise ValueError("observations passed to the normaliser contain NaN or inf")
        x = torch.where(w.bool().unsqueeze(-1), x, 0.0)
        n_b = w.sum(-1)  # [B]
        mean_b = (x * w.unsqueeze(-1)).sum(1) / n_b.clamp_min(1.0).unsqueeze(-1)
        m2_b = ((x - mean_b.unsqueeze(1)).square() * w.unsqueeze(-1)).sum(1)
        total = self.count + n_b
        share = torch.where(total > 0, n_b / total.clamp_min(1.0), 0.0).unsqueeze(-1)
        delta = mean_b - self.mean
        # Chan et al.: the pairwise combination of (count, mean, M2) with the batch's
        self.mean.add_(delta * share)
        self.m2.add_(m2_b + delta.square() * self.count.unsqueeze(-1) * share)
        self.count.copy_(total)

    @torch.no_grad()
    def refresh(self) -> torch.Tensor:
        """Apply the running statistics (of trials that have seen states); returns how far each
        trial's map moved, ``[B]``: max over coordinates of |Δloc|/scale_old +
        |log(scale_new/scale_old)| (0 where nothing changed)."""
        seen = (self.count > 0).unsqueeze(-1)
        var = self.var
        new_loc = torch.where(seen, self.mean, self.loc)
        new_scale = torch.where(seen & (var > self.min_var), var.sqrt(), torch.where(seen, 1.0, self.scale))
        moved = ((new_loc - self.loc).abs() / self.scale + (new_scale / self.scale).log().abs()).amax(-1)
        self.loc.copy_(new_loc)
        self.scale.copy_(new_scale)
        return moved

    def forward(self, observation: torch.Tensor, trial: torch.Tensor | None = None) -> torch.Tensor:
        """(s − loc)/scale; ``trial`` ``observation.shape[:-1]`` int64 picks each row's trial
        (``None``: B must be 1)."""
        if observation.shape[-1] != self.obs_dim:
            raise ValueError(f"observation must end in {self.obs_dim}; got {tuple(observation.shape)}")
        if trial is None:
            if self.trials != 1:
                raise ValueError(f"a normaliser of {self.trials} trials needs the trial of each observation")
            loc, scale = self.loc[0], self.scale[0]
        else:
            loc, scale = self.loc[trial], self.scale[trial]
        out = (observation - loc.to(observation.dtype)) / scale.to(observation.dtype)
        if self.clip is not None:
            out = out.clamp(-self.clip, self.clip)
        return out

    def extra_repr(self) -> str:
        return f"obs_dim={self.obs_dim}, trials={self.trials}, min_var={self.min_var}, clip={self.clip}"


def remap_linear_theta(
    theta: torch.Tensor,
    old_loc: torch.Tensor,
    old_scale: torch.Tensor,
    new_loc: torch.Tensor,
    new_scale: torch.Tensor,
    action_dim: int,
    *,
    bias: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The θ′ that acts under the map (μ′, σ′) as θ acted under (μ, σ), and log|det ∂θ′/∂θ|.

    For the linear policy on normalised features, a = Wᵀ s̃ + b with s̃ = (s − μ)/σ and
    Θ = [W; b] (row-major ``[o + 1, k]``, ``identity_bias`` features): since
    s̃ = (σ′/σ) ⊙ s̃′ + (μ′ − μ)/σ,

        W′ = diag(σ′/σ) W,    b′ = b + Wᵀ (μ′ − μ)/σ,

    gives the same action for every s. θ ↦ θ′ is linear and block triangular, so
    log|det| = k Σᵢ log(σ′ᵢ/σᵢ). Without the bias row (``identity`` features) only σ may change.

    Args:
        theta: ``[..., d]``, d = (o + 1)·k (``bias``) or o·k.
        old_loc, old_scale, new_loc, new_scale: ``[..., o]``, broadcastable against θ's batch.
        action_dim: k.

    Returns:
        (θ′ ``[..., d]``, log|det| ``[...]``).
    """
    o = old_loc.shape[-1]
    k = int(action_dim)
    if theta.shape[-1] != (o + int(bias)) * k:
        raise ValueError(
            f"theta must end in d = (o{' + 1' if bias else ''})·k = {(o + int(bias)) * k}; got {tuple(theta.shape)}"
        )
    ratio = new_scale / old_scale
    w = theta[..., : o * k].unflatten(-1, (o, k))
    w_new = w * ratio.unsqueeze(-1)
    log_det = k * ratio.log().sum(-1)
    if not bias:
        if not bool((new_loc == old_loc).all()):
            raise ValueError("without a bias feature a change of the normaliser's mean cannot be absorbed in θ")
        return w_new.flatten(-2), log_det.expand(theta.shape[:-1])
    shift = (new_loc - old_loc) / old_scale
    b_new = theta[..., o * k :] + (w * shift.unsqueeze(-1)).sum(-2)
    return torch.cat([w_new.flatten(-2), b_new], dim=-1), log_det.expand(theta.shape[:-1])


def remap_linear_tau(
    tau: torch.Tensor,
    old_loc: torch.Tensor,
    old_scale: torch.Tensor,
    new_loc: torch.Tensor,
    new_scale: torch.Tensor,
    action_dim: int,
    *,
    bias: bool = True,
) -> torch.Tensor:
    """The marginal standard deviations of θ′ (:func:`remap_linear_theta`) for θ ~ N(η, diag τ²):
    W′'s are τ_W σ′/σ; b′ = b + Wᵀ Δ (Δ = (μ′ − μ)/σ) has variance τ_b² + Σᵢ τ_Wᵢ² Δᵢ² (the image is
    not diagonal; these are its diagonal). Shapes as :func:`remap_linear_theta`."""
    o, k = old_loc.shape[-1], int(action_dim)
    ratio = new_scale / old_scale
    tau_w = tau[..., : o * k].unflatten(-1, (o, k))
    parts = [(tau_w * ratio.unsqueeze(-1)).flatten(-2)]
    if bias:
        shift = (new_loc - old_loc) / old_scale
        parts.append((tau[..., o * k :].square() + (tau_w.square() * shift.square().unsqueeze(-1)).sum(-2)).sqrt())
    return torch.cat(parts, -1)


def remap_records(records, normalizer: ObservationNormalizer, *, action_dim: int, bias: bool = True):
    """Records ``[*B, n]`` earned under older maps (their ``obs_loc``/``obs_scale``), expressed
    in ``normalizer``'s current map: each θ becomes the θ′ that runs the same policy (so the
    record's return is θ′'s), ``sample_log_prob`` becomes log q(θ′) = log p(θ|ρ′) − log|det|
    (the exact density of θ′, whose sampler is the image of p(·|ρ′)), ``sampler_eta`` its mean
    and ``sampler_tau`` its marginal standard deviations (the image is not diagonal: only
    ``sample_log_prob`` is exact, and it is what the importance weights read), ``obs_loc``/
    ``obs_scale`` the current map. Returns a new TensorDict; needs a normaliser without ``clip``
    (a clipped map is not affine). B′ = 1 or prod(B) trials of statistics.
    """
    if normalizer.clip is not None:
        raise ValueError("a normaliser with clip is not affine: records cannot be remapped")
    theta = records.get("theta")
    batch_shape = tuple(records.batch_size[:-1])
    o = normalizer.obs_dim
    shape = (*([1] * len(batch_shape)), 1, o) if normalizer.trials == 1 else (*batch_shape, 1, o)
    new_loc = normalizer.loc.to(theta.dtype).reshape(shape)
    new_scale = normalizer.scale.to(theta.dtype).reshape(shape)
    old_loc, old_scale = records.get("obs_loc"), records.get("obs_scale")
    theta_new, log_det = remap_linear_theta(theta, old_loc, old_scale, new_loc, new_scale, action_dim, bias=bias)
    out = records.clone(recurse=False)
    out.set("theta", theta_new)
    out.set("obs_loc", new_loc.expand_as(old_loc).clone())
    out.set("obs_scale", new_scale.expand_as(old_scale).clone())
    if "sample_log_prob" in records.keys():
        out.set("sample_log_prob", records.get("sample_log_prob") - log_det)
    if "sampler_eta" in records.keys():
        eta, tau = records.get("sampler_eta"), records.get("sampler_tau").to(theta.dtype)
        out.set("sampler_eta", remap_linear_theta(eta, old_loc, old_scale, new_loc, new_scale, action_dim, bias=bias)[0])
        new_tau = remap_linear_tau(tau, old_loc, old_scale, new_loc.expand_as(old_loc), new_scale.expand_as(old_scale), action_dim, bias=bias)
        out.set("sampler_tau", new_tau.to(records.get("sampler_tau").dtype))
    return out
