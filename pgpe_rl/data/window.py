"""The reuse window as TorchRL replay-buffer parts: a writer that keeps the last K iterations and a
sampler that reads them (§4.2.1: all earlier samples; §4.3.3: the last 5 iterations).

* :class:`IterationWindowWriter` keeps the records of the last K *iterations*, counted by the
  value of each record's ``iteration`` entry: after writing iteration i it holds the records with
  iteration > i − K. torchrl's ``RoundRobinWriter`` over ``max_size = K·N`` keeps the same set only
  while every iteration adds exactly N records; this one also takes iterations of varying size or
  skipped iterations. It is a ring over the storage's first dimension whose start and length it
  keeps, so it knows the window's slots in chronological order (``rb[:]`` of a torchrl buffer is
  storage order, not chronological, after wrap-around: ``../shared/TORCHRL_NOTES.md``).
* :class:`WindowSampler` draws M records of that window uniformly without replacement (one
  independent draw per call, no epochs), returned oldest first: a minibatch for a stochastic
  importance-weighted estimate over a window too large to read whole.

Both work in any ``torchrl.data.ReplayBuffer``; :class:`pgpe_rl.data.EpisodeStore` is one built
on them. The writer never grows the storage: a write whose window would not fit raises before
anything is written (the store reserves room first).
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage
from torchrl.data.replay_buffers.writers import Writer

__all__ = ["IterationWindowWriter", "WindowSampler"]


class IterationWindowWriter(Writer):
    """Keeps the records of the last ``window`` iterations, in a ring over the storage.

    Args:
        window: K ≥ 1, or ``None`` to keep every record (until the storage is full: then a write
            raises).
        iteration_key: the entry holding each record's iteration, one int64 per record (constant
            over any trial dimensions the records carry after the first).

    Records are written in chronological order: within one ``extend`` the iterations must not
    decrease, and none may be older than the newest stored one.
    """

    def __init__(self, window: int | None = None, *, iteration_key: str = "iteration") -> None:
        if window is not None and (isinstance(window, bool) or not isinstance(window, int) or window < 1):
            raise ValueError(f"window must be a positive int (K >= 1) or None; got {window!r}")
        super().__init__()
        self.window = window
        self.iteration_key = iteration_key
        self._reset()

    def _reset(self) -> None:
        self._groups: deque[tuple[int, int]] = deque()  # (iteration, number of records), oldest first
        self._start = 0  # slot of the oldest record
        self._len = 0  # records in the window
        self._write_count = 0

    # ------------------------------------------------------------------ what the window holds
    @property
    def capacity(self) -> int:
        """Slots of the registered storage's first dimension (0 without one)."""
        return 0 if self._storage is None else int(self._storage.max_size)

    @property
    def iterations(self) -> list[int]:
        """The iterations in the window, oldest first."""
        return [it for it, _ in self._groups]

    @property
    def newest(self) -> int | None:
        return self._groups[-1][0] if self._groups else None

    def __len__(self) -> int:
        return self._len

    def window_index(self) -> torch.Tensor:
        """The storage slots of the window's records, oldest first (int64 ``[n]``)."""
        if self._len == 0:
            return torch.zeros(0, dtype=torch.long)
        return (self._start + torch.arange(self._len)) % self.capacity

    # ------------------------------------------------------------------ planning
    def row_iterations(self, data: TensorDictBase) -> torch.Tensor:
        """The iteration of each of ``data``'s records (its first dimension), after checking that
        it is one int64 per record and that the records are in chronological order.

        Raises:
            ValueError: not int64, differing across a record's trial dimensions, decreasing, or
                older than the newest stored iteration.
        """
        its = data.get(self.iteration_key, None)
        if its is None:
            raise ValueError(f"records lack the {self.iteration_key!r} entry the window counts")
        if its.dtype != torch.int64 or tuple(its.shape) != tuple(data.batch_size):
            raise ValueError(
                f"{self.iteration_key!r} must be one int64 per record; got shape "
                f"{tuple(its.shape)} and dtype {str(its.dtype).removeprefix('torch.')} for records "
                f"of batch {tuple(data.batch_size)}"
            )
        rows = its.reshape(its.shape[0], -1)
        if not bool((rows == rows[:, :1]).all()):
            raise ValueError(
                f"each record's {self.iteration_key!r} must be the same over its trial dimensions"
            )
        rows = rows[:, 0]
        if rows.numel() > 1 and not bool((rows[1:] >= rows[:-1]).all()):
            raise ValueError(
                f"records must be written in chronological order (non-decreasing "
                f"{self.iteration_key!r}); got {rows.tolist()}"
            )
        newest = self.newest
        if newest is not None and int(rows[0]) < newest:
            raise ValueError(
                f"iteration {int(rows[0])} is older than the newest stored iteration {newest}"
            )
        return rows

    @staticmethod
    def _runs(rows: torch.Tensor) -> list[tuple[int, int, int]]:
        """(iteration, first, end) of each run of equal iterations."""
        values, counts = torch.unique_consecutive(rows, return_counts=True)
        out, first = [], 0
        for value, count in zip(values.tolist(), counts.tolist(), strict=True):
            out.append((value, first, first + count))
            first += count
        return out

    def _evicted(self, groups: deque[tuple[int, int]], iteration: int) -> int:
        """Pop from ``groups`` the iterations that leave the window once ``iteration`` is in;
        returns their number of records."""
        gone = 0
        if self.window is not None:
            while groups and groups[0][0] <= iteration - self.window:
                gone += groups.popleft()[1]
        return gone

    def required_capacity(self, rows: torch.Tensor) -> int:
        """The most records the window holds while records with iterations ``rows`` are written
        (what the storage must have room for); nothing changes."""
        groups, length, most = deque(self._groups), self._len, self._len
        for iteration, first, end in self._runs(rows):
            length -= self._evicted(groups, iteration)
            length += end - first
            groups.append((iteration, end - first))
            most = max(most, length)
        return most

    # ------------------------------------------------------------------ writing
    def extend(self, data: Sequence) -> torch.Tensor:
        """Write ``data``'s records (first dimension) at the window's end, evicting the iterations
        that fall out of it; returns their storage slots."""
        if not isinstance(data, TensorDictBase):
            raise TypeError(f"{type(self).__name__} writes TensorDicts; got {type(data).__name__}")
        if data.batch_dims < 1 or data.batch_size[0] == 0:
            raise ValueError(f"extend needs at least one record; got batch {tuple(data.batch_size)}")
        rows = self.row_iterations(data)
        needed = self.required_capacity(rows)
        if needed > self.capacity:
            raise RuntimeError(
                f"the window needs {needed} records but the storage holds {self.capacity}: give "
                f"the storage max_size >= {needed}"
            )
        written = []
        for iteration, first, end in self._runs(rows):
            gone = self._evicted(self._groups, iteration)
            if gone:
                self._start = (self._start + gone) % self.capacity
                self._len -= gone
            count = end - first
            index = (self._start + self._len + torch.arange(count)) % self.capacity
            self._storage.set(index, data[first:end])
            self._len += count
            if self._groups and self._groups[-1][0] == iteration:
                self._groups[-1] = (iteration, self._groups[-1][1] + count)
            else:
                self._groups.append((iteration, count))
            written.append(index)
        self._write_count += int(rows.numel())
        index = torch.cat(written)
        for entity in self._storage._attached_entities_iter():
            entity.mark_update(index)
        return index

    def add(self, data: Any) -> int:
        """Write one record (a TensorDict without the record dimension); returns its slot."""
        return int(self.extend(data.unsqueeze(0))[0])

    def rebase(self) -> None:
        """The window now lies in slots 0 … n−1 of a new storage (after the store grew it)."""
        self._start = 0

    def _empty(self, empty_write_count: bool = True) -> None:
        write_count = self._write_count
        self._reset()
        if not empty_write_count:
            self._write_count = write_count

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {
            "window": self.window,
            "groups": [[it, c] for it, c in self._groups],
            "start": self._start,
            "len": self._len,
            "write_count": self._write_count,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._groups = deque((int(it), int(c)) for it, c in state_dict["groups"])
        self._start = int(state_dict["start"])
        self._len = int(state_dict["len"])
        self._write_count = int(state_dict.get("write_count", self._len))

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(exist_ok=True)
        with open(path / "metadata.json", "w") as f:
            json.dump(self.state_dict(), f)

    def loads(self, path) -> None:
        with open(Path(path) / "metadata.json") as f:
            self.load_state_dict(json.load(f))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(window={self.window}, records={self._len}, iterations={self.iterations})"


class WindowSampler(Sampler):
    """Draws records of an :class:`IterationWindowWriter`'s window.

    ``sample(storage, M)`` picks M distinct records of the window, each M-subset equally likely
    (``torch.randperm`` with the buffer's generator, so a seeded buffer draws the same minibatches
    every run), and returns their slots oldest first. Each call is an independent draw: unlike
    torchrl's ``SamplerWithoutReplacement`` there are no epochs to remember, so the sampler has no
    state of its own to save.

    Args:
        writer: the writer whose window is sampled (the one of the same buffer).
    """

    requires_shared_state = False

    def __init__(self, writer: IterationWindowWriter) -> None:
        self.writer = writer

    def _sampleable_count(self, storage: Storage, batch_size: int) -> int:
        return len(self.writer)

    def can_sample(self, storage: Storage, batch_size: int) -> bool:
        return 0 < batch_size <= len(self.writer)

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        n = len(self.writer)
        if n == 0:
            raise ValueError("the window is empty: nothing to sample")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or not 0 < batch_size <= n:
            raise ValueError(
                f"batch_size must be an int in [1, {n}] (records in the window, drawn without "
                f"replacement); got {batch_size!r}"
            )
        pick = torch.randperm(n, generator=self._rng)[:batch_size].sort().values
        return self.writer.window_index()[pick], {}

    def _empty(self) -> None:
        return

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        return

    def dumps(self, path) -> None:
        Path(path).mkdir(exist_ok=True)

    def loads(self, path) -> None:
        return

    def __repr__(self) -> str:
        return f"{type(self).__name__}(records={len(self.writer)})"
