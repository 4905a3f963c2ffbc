"""Counter-based seeds: one independent random stream per (seed, stream name, index).

Two streams must never share a seed: ``ToyEnv(seed=s)`` and ``torch.Generator().manual_seed(s)``
draw the same normals, so an env seeded like the θ sampler would start every episode at the θ
noise and bias every estimator. Hashing (seed, stream, index) gives each stream its own seed, and
lets a resumed or re-ordered computation redraw exactly the same numbers.
"""

from __future__ import annotations

import hashlib

import torch

__all__ = ["derive_seed", "derived_generator"]


def derive_seed(base: int, stream: str, index: int | None = None) -> int:
    """A 63-bit seed for the stream ``stream`` (and ``index``, e.g. the iteration) of run ``base``."""
    key = f"{base}:{stream}" if index is None else f"{base}:{stream}:{index}"
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little") >> 1


def derived_generator(base: int, stream: str, index: int | None = None) -> torch.Generator:
    """A CPU generator seeded with :func:`derive_seed`."""
    return torch.Generator().manual_seed(derive_seed(base, stream, index))
