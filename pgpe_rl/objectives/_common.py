"""Reading records out of a TensorDict with errors that name the key and the shapes."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from pgpe_rl.estimators import effective_sample_size
from pgpe_rl.estimators.reinforce import TrajectoryStatistics

__all__ = [
    "RecordKeysLoss",
    "SampleReuseLoss",
    "check_reuse_options",
    "check_record_batch",
    "read_per_record",
    "read_entry",
    "read_gaussian_records",
    "newest_iteration",
    "summarize_baseline",
]

_NO_BATCH = torch.Size([])


def check_reuse_options(weighting: str, truncation: float | None) -> None:
    """The sample-reuse options every loss module takes: ``weighting`` none | naive | importance,
    ``truncation`` c > 0 or None, for importance weights only."""
    if weighting not in ("none", "naive", "importance"):
        raise ValueError(f"weighting must be 'none', 'naive' or 'importance'; got {weighting!r}")
    if truncation is not None and weighting != "importance":
        raise ValueError(f"truncation applies to importance weights; got truncation={truncation!r} with weighting={weighting!r}")
    if truncation is not None and not truncation > 0:
        raise ValueError(f"truncation must be > 0 or None; got {truncation!r}")


def check_record_batch(td: TensorDictBase, batch: torch.Size) -> int:
    """The records must have batch ``[*B, n]`` for the module's trial dims ``*B``; returns n."""
    nb = len(batch)
    if td.batch_dims != nb + 1 or td.batch_size[:nb] != batch:
        hint = ""
        if nb and td.batch_dims == nb + 1 and td.batch_size[1:] == batch:
            hint = (": records first, [n, *B], as TorchRL's ReplayBuffer stores and samples them? "
                    "Pass records.movedim(0, -1) (pgpe_rl's EpisodeStore reads [*B, n])")
        elif td.batch_dims == 0:
            hint = ": a TensorDict without batch dims (records.auto_batch_size_(batch_dims=len(*B) + 1) sets them)"
        raise ValueError(
            f"records must have batch size [*B, n] with *B = {list(batch)} (the trial dims of the "
            f"parameters); got {list(td.batch_size)}{hint}"
        )
    n = td.batch_size[-1]
    if n == 0:
        raise ValueError("no records (n = 0)")
    return n


def read_per_record(
    td: TensorDictBase, key: NestedKey, batch: torch.Size, event_shape: tuple[int, ...], name: str,
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """``td[key]`` checked to be ``[*B, n, *event_shape]`` (a trailing singleton is accepted for
    per-record scalars, as TorchRL writes rewards ``[..., 1]``), cast to ``dtype`` if given
    (floating and integer entries alike)."""
    expected = (*batch, check_record_batch(td, batch), *event_shape)
    return read_entry(td, key, expected, name, dtype, scalar=event_shape == ())


def read_entry(
    td: TensorDictBase, key: NestedKey, expected: tuple[int, ...], name: str, dtype: torch.dtype | None = None,
    scalar: bool = False,
) -> torch.Tensor:
    """:func:`read_per_record` with the batch checked already (several entries, one check):
    ``td[key]`` of shape ``expected`` = ``(*B, n, *event_shape)``, ``scalar`` where the event
    shape is ``()`` (the trailing singleton is then accepted), cast as there."""
    try:
        x = td[key]  # td.get(key, None) costs 1.5 µs, this 0.3
    except KeyError:
        raise KeyError(f"records have no entry {key!r} ({name}); present: {sorted(map(str, td.keys(True, True)))}") from None
    if scalar and x.shape == (*expected, 1):
        x = x.squeeze(-1)
    if x.shape != expected:
        raise ValueError(f"records entry {key!r} ({name}) must have shape {list(expected)}; got {list(x.shape)}")
    if dtype is not None and (x.is_complex() or x.dtype == torch.bool):
        raise ValueError(f"records entry {key!r} ({name}) must hold real numbers; got {x.dtype}")
    if dtype is not None and x.dtype != dtype:
        x = x.to(dtype)  # integer returns too: an int64 baseline would be truncated (b* −7.63 → −7)
    return x


def newest_iteration(td: TensorDictBase, key: NestedKey, batch: torch.Size) -> TensorDictBase:
    """Keep only the records of the newest iteration, if the records carry an iteration entry."""
    it = td.get(key, None)
    if it is None:
        return td
    n = check_record_batch(td, batch)
    if tuple(it.shape) == (*batch, n, 1):
        it = it.squeeze(-1)
    flat = it.reshape(-1, n)
    if not bool((flat == flat[:1]).all()):
        raise ValueError(f"records entry {key!r} differs across trials; every trial must hold the same iterations")
    mask = flat[0] == flat[0].max()
    if bool(mask.all()):
        return td
    return td[..., mask]


def summarize_baseline(b, batch: torch.Size, like: torch.Tensor) -> torch.Tensor:
    """One number per trial for logging: the baseline itself when it is a constant, otherwise the
    mean over samples/coordinates (and over both blocks for a per-block baseline)."""
    if isinstance(b, tuple):
        return 0.5 * (summarize_baseline(b[0], batch, like) + summarize_baseline(b[1], batch, like))
    if isinstance(b, torch.Tensor) and b.shape == batch and b.dtype == like.dtype and b.device == like.device:
        return b  # one per trial already (a fresh tensor of the estimator's)
    b = torch.as_tensor(b, dtype=like.dtype, device=like.device)
    if b.ndim == 0:
        return b.expand(batch).clone()
    nb = len(batch)
    if b.ndim > nb:
        b = b.reshape(*batch, -1).mean(-1)
    return b


class RecordKeysLoss(LossModule):
    """A LossModule whose ``in_keys`` are the record keys of :meth:`_record_keys`, computed on first
    use and again when the keys are renamed (``set_keys``)."""

    def _record_keys(self) -> list:
        raise NotImplementedError

    def _set_in_keys(self) -> None:
        self._in_keys = self._record_keys()

    @property
    def in_keys(self):
        if getattr(self, "_in_keys", None) is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()


class SampleReuseLoss(RecordKeysLoss):
    """What the PGPE and REINFORCE loss modules share: the options of baselines and sample
    reuse, the moving-average state, importance-weight post-processing, and the output
    TensorDict with its diagnostics.

    Subclasses define ``_AcceptedKeys``, ``_record_keys()`` and ``forward``.
    """

    _BASELINES: tuple[str, ...] = ("none", "moving", "optimal")
    _LOSS_KEY = "loss"

    def __init__(
        self, batch_shape: torch.Size, like: torch.Tensor, *, baseline: str, weighting: str,
        truncation: float | None, self_normalize: bool, xi: float, leave_one_out: bool,
    ) -> None:
        if baseline not in self._BASELINES:
            raise ValueError(f"baseline must be one of {', '.join(map(repr, self._BASELINES))}; got {baseline!r}")
        check_reuse_options(weighting, truncation)
        if baseline == "moving" and weighting != "none":
            raise ValueError(
                "baseline='moving' is the on-policy moving average of §3.3.1 (weighting='none'); "
                f"with weighting={weighting!r} use baseline='optimal'"
            )
        if self_normalize and weighting != "importance":
            raise ValueError(f"self_normalize applies to importance weights; got weighting={weighting!r}")
        if not 0.0 < xi <= 1.0:
            raise ValueError(f"xi must be in (0, 1]; got {xi!r}")
        if leave_one_out and not baseline.startswith("optimal"):
            raise ValueError(f"leave_one_out applies to the optimal baselines; got baseline={baseline!r}")
        super().__init__()
        self.baseline_type = baseline
        self.weighting = weighting
        self.truncation = truncation
        self.self_normalize = bool(self_normalize)
        self.xi = float(xi)
        self.leave_one_out = bool(leave_one_out)
        self.register_buffer("moving_baseline", torch.full(batch_shape, float("nan"), dtype=like.dtype, device=like.device))
        self._in_keys = None

    # -- shared pieces of the estimator ----------------------------------------------------
    def _moving(self, returns: torch.Tensor) -> torch.Tensor:
        """Per-sample moving-average baselines (§3.3.1) from the carried state; advances it."""
        from pgpe_rl.estimators import moving_average_baseline

        state = self.moving_baseline
        init = None if bool(torch.isnan(state).all()) else state
        b, nxt = moving_average_baseline(returns, init, self.xi)
        self.moving_baseline.copy_(nxt)
        return b

    def _post_process(self, log_w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Truncation min{w, c}, then optional self-normalisation, in log space."""
        from pgpe_rl.estimators import self_normalize_log_weights, truncate_log_weights

        log_w, truncated = truncate_log_weights(log_w, self.truncation)
        if self.self_normalize:
            log_w = self_normalize_log_weights(log_w)
        return log_w, truncated

    def _output(self, loss, b, log_w, truncated, grad_norm, n_used: int, batch: torch.Size, like: torch.Tensor, ess=None,
                n_kept=None, diagnostics=None):
        """The output TensorDict: the loss and the diagnostics (``ess`` where the estimator
        computed it already; ``n_kept`` [*B]: the records each trial's estimate used, where that
        is fewer than those passed, the denominator of ``frac_truncated``; ``diagnostics``: a
        mapping with the entries ``ess``, ``max_log_weight``, ``max_weight`` and
        ``frac_truncated`` where the estimator computed them all, which are then used as they are)."""
        if diagnostics is None:
            diagnostics = self._diagnostics(log_w, truncated, n_used, batch, like, ess, n_kept)
        return self._output_of(loss, summarize_baseline(b, batch, like), diagnostics, grad_norm, n_used)

    def _output_of(self, loss, baseline: torch.Tensor, diagnostics, grad_norm: torch.Tensor, n_used: int) -> TensorDict:
        """The output TensorDict of :meth:`_output` from its entries (``baseline`` [*B]), built
        without the constructor's checks (entries of this module's own making, tensors [*B]
        under batch size []: they hold by construction, and cost a third of the build)."""
        return TensorDict._new_unsafe(
            {
                self._LOSS_KEY: loss,
                "baseline": baseline,
                "ess": diagnostics["ess"],
                "max_log_weight": diagnostics["max_log_weight"],
                "max_weight": diagnostics["max_weight"],
                "frac_truncated": diagnostics["frac_truncated"],
                "grad_norm": grad_norm,
                "n_records": torch.from_numpy(np.array(n_used, np.int64)),  # half of torch.scalar_tensor's cost
            },
            batch_size=_NO_BATCH,
            nested=False,
        )

    @staticmethod
    @torch.no_grad()
    def _diagnostics(log_w, truncated, n_used: int, batch: torch.Size, like: torch.Tensor, ess, n_kept) -> dict:
        """``ess``, ``max_log_weight``, ``max_weight`` and ``frac_truncated`` from the
        log-weights (as :meth:`_output` says)."""
        if log_w is None:
            ess = torch.full(batch, float(n_used), dtype=like.dtype, device=like.device)
            max_lw = torch.zeros(batch, dtype=like.dtype, device=like.device)
            frac = torch.zeros(batch, dtype=like.dtype, device=like.device)
        else:
            if ess is None:
                ess = effective_sample_size(log_w)
            max_lw = log_w.amax(-1)
            if truncated is None:  # no truncation
                frac = torch.zeros(batch, dtype=like.dtype, device=like.device)
            else:
                frac = truncated.sum(-1, dtype=like.dtype)
                frac = frac.div_(truncated.shape[-1]) if n_kept is None else frac / n_kept.to(like.dtype)
        return {"ess": ess, "max_log_weight": max_lw, "max_weight": max_lw.exp(), "frac_truncated": frac}


def read_gaussian_records(
    td: TensorDictBase, keys, batch: torch.Size, ell: int, k: int, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(features [*B, n, T, ℓ], action [*B, n, T, k], return [*B, n])`` of REINFORCE-family
    records, checked against the policy's ℓ and k (``keys``: a loss's ``tensor_keys``)."""
    check_record_batch(td, batch)
    raw = td.get(keys.features, None)
    if raw is None:
        raise KeyError(f"records have no entry {keys.features!r} (features); present: {sorted(map(str, td.keys(True, True)))} "
                       "(records of episodes that end early hold their length and the trajectory statistics instead)")
    if raw.ndim != len(batch) + 3:
        raise ValueError(f"records entry {keys.features!r} must have shape [*B, n, T, ℓ]; got {list(raw.shape)}")
    t_len = raw.shape[-2]
    features = read_per_record(td, keys.features, batch, (t_len, ell), "features", dtype)
    action = read_per_record(td, keys.action, batch, (t_len, k), "action", dtype)
    returns = read_per_record(td, keys.returns, batch, (), "return", dtype)
    return features, action, returns


def read_statistics(td: TensorDictBase, keys, batch: torch.Size, ell: int, k: int) -> TrajectoryStatistics | None:
    """The records' trajectory statistics (``features_gram`` Σₜ φₜφₜᵀ ``[ℓ, ℓ]``,
    ``features_action`` Σₜ φₜaₜᵀ ``[ℓ, k]``, ``action_sq`` Σₜ aₜ⊙aₜ ``[k]``) in float64 as a
    :class:`~pgpe_rl.estimators.reinforce.TrajectoryStatistics`, or ``None`` when they hold none
    (``keys``: a loss's ``tensor_keys``)."""
    names = {keys.features_gram: (ell, ell), keys.features_action: (ell, k), keys.action_sq: (k,)}
    present = [key for key in names if td.get(key, None) is not None]
    if not present:
        return None
    if len(present) != len(names):
        missing = [key for key in names if key not in present]
        raise KeyError(f"records hold the trajectory statistics {present} but not {missing}: all three or none")
    return TrajectoryStatistics(*(
        read_per_record(td, key, batch, shape, str(key), torch.float64) for key, shape in names.items()
    ))


def read_length(td: TensorDictBase, keys, batch: torch.Size, stats) -> torch.Tensor | None:
    """The records' per-record ``length`` Lₙ (episodes that end early, ``int64 [*B, n]``), or
    ``None`` where they hold none (fixed-length records); a length needs the statistics ``stats``
    of :func:`read_statistics` (such records keep no per-step entries)."""
    if td.get(keys.length, None) is None:
        return None
    if stats is None:
        raise KeyError(f"records with a per-record {keys.length!r} (episodes that end early) need the trajectory "
                       "statistics (features_gram, features_action, action_sq)")
    return read_per_record(td, keys.length, batch, (), "length", torch.int64)


def read_family_records(
    td: TensorDictBase, keys, batch: torch.Size, ell: int, k: int, dtype: torch.dtype, *, statistics: bool = False
):
    """The REINFORCE family's records: ``(features, action, returns, stats, length)``.

    Records of episodes that end early hold a ``length`` and the statistics of the steps taken:
    then ``features`` and ``action`` are ``None`` (not read) and ``length`` is ``int64 [*B, n]``.
    Fixed-length records give their steps, ``length`` ``None``, and their statistics where
    ``statistics`` (``None`` otherwise, or where they hold none)."""
    has_length = td.get(keys.length, None) is not None
    stats = read_statistics(td, keys, batch, ell, k) if statistics or has_length else None
    length = read_length(td, keys, batch, stats)
    if length is None:
        features, action, returns = read_gaussian_records(td, keys, batch, ell, k, dtype)
        return features, action, returns, stats, None
    return None, None, read_per_record(td, keys.returns, batch, (), "return", dtype), stats, length
