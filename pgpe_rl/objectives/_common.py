"""Reading records out of a TensorDict with errors that name the key and the shapes."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = ["check_record_batch", "read_per_record", "read_gaussian_records", "newest_iteration", "summarize_baseline"]


def check_record_batch(td: TensorDictBase, batch: torch.Size) -> int:
    """The records must have batch ``[*B, n]`` for the module's trial dims ``*B``; returns n."""
    nb = len(batch)
    if td.batch_dims != nb + 1 or td.batch_size[:nb] != batch:
        raise ValueError(
            f"records must have batch size [*B, n] with *B = {list(batch)} (the trial dims of the "
            f"parameters); got {list(td.batch_size)}"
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
    per-record scalars, as TorchRL writes rewards ``[..., 1]``)."""
    n = check_record_batch(td, batch)
    x = td.get(key, None)
    if x is None:
        raise KeyError(f"records have no entry {key!r} ({name}); present: {sorted(map(str, td.keys(True, True)))}")
    expected = (*batch, n, *event_shape)
    if event_shape == () and tuple(x.shape) == (*expected, 1):
        x = x.squeeze(-1)
    if tuple(x.shape) != expected:
        raise ValueError(f"records entry {key!r} ({name}) must have shape {list(expected)}; got {list(x.shape)}")
    if dtype is not None and x.is_floating_point():
        x = x.to(dtype)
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
    b = torch.as_tensor(b, dtype=like.dtype, device=like.device)
    if b.ndim == 0:
        return b.expand(batch).clone()
    nb = len(batch)
    if b.ndim > nb:
        b = b.reshape(*batch, -1).mean(-1)
    return b


def read_gaussian_records(
    td: TensorDictBase, keys, batch: torch.Size, ell: int, k: int, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(features [*B, n, T, ℓ], action [*B, n, T, k], return [*B, n])`` of REINFORCE-family
    records, checked against the policy's ℓ and k (``keys``: a loss's ``tensor_keys``)."""
    check_record_batch(td, batch)
    raw = td.get(keys.features, None)
    if raw is None:
        raise KeyError(f"records have no entry {keys.features!r} (features)")
    if raw.ndim != len(batch) + 3:
        raise ValueError(f"records entry {keys.features!r} must have shape [*B, n, T, ℓ]; got {list(raw.shape)}")
    t_len = raw.shape[-2]
    features = read_per_record(td, keys.features, batch, (t_len, ell), "features", dtype)
    action = read_per_record(td, keys.action, batch, (t_len, k), "action", dtype)
    returns = read_per_record(td, keys.returns, batch, (), "return", dtype)
    return features, action, returns
