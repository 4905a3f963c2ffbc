"""The replay store of (θ, trajectory) records with their sampling distribution.

See ``docs/DESIGN.md`` for the record schema.
"""

from __future__ import annotations

from pgpe_rl.data.store import EpisodeStore, StoreCorruptError, StoreSchemaError
from pgpe_rl.data.window import IterationWindowWriter, WindowSampler

__all__ = ["EpisodeStore", "IterationWindowWriter", "StoreCorruptError", "StoreSchemaError", "WindowSampler"]
