"""The replay store of per-episode records, on torchrl's ``LazyTensorStorage`` (§4.2).

Sample reuse (IW-PGPE, §4.2.1; truncated reuse of the last 5 iterations, §4.3.3) needs every
record of the last K iterations, with the sampler ρ′ that drew each: one record per episode, in
the schema of ``docs/DESIGN.md`` (``theta``, ``return``, ``sample_log_prob``, ``sampler_*``,
``iteration``, and ``features``/``action`` for the REINFORCE family).

Layout: a ring buffer over a ``LazyTensorStorage`` whose first dimension indexes records and
whose remaining batch dimensions are the trials ``[*B]`` (records added as ``[*B, N]`` are stored
as ``[N, *B]`` and read back as ``[*B, n]``). We keep our own start/length pointers instead of
reading the storage in index order: after wrap-around torchrl's ``storage[:]`` is in storage
order, not chronological (``../shared/TORCHRL_NOTES.md``). We do not use a ``ReplayBuffer``: the
losses read the whole window, nothing samples from it.

Save/load write one ``torch.save`` file (tensors, strings, ints and lists only, so
``torch.load(weights_only=True)`` reads it) atomically: temporary file in the same directory,
fsync, ``os.replace``, fsync of the directory.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Mapping
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage

from pgpe_rl._io import atomic_torch_save

__all__ = ["EpisodeStore", "StoreCorruptError", "StoreSchemaError"]

_FORMAT = "pgpe_rl.EpisodeStore"
_VERSION = 1


class StoreSchemaError(ValueError):
    """Records or a loaded file do not match the store's θ dimension, keys, shapes or dtypes."""


class StoreCorruptError(ValueError):
    """A store file cannot be read (truncated, not a store, or from another format version)."""


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


class EpisodeStore:
    """Records of the last K iterations, read back in chronological order.

    Args:
        window: K ≥ 1, the number of most recent iterations kept (by value of ``iteration``:
            after adding iteration i the store holds the records with iteration > i − K); ``None``
            keeps everything.
        theta_dim: the expected d of ``theta`` (``None``: taken from the first records). Records or
            a file with another d are refused.
        theta_key, iteration_key: key names of θ and of the iteration.

    Each :meth:`add` takes the records of one iteration, a TensorDict ``[*B, N]`` with the same
    keys, per-record shapes, dtypes and ``*B`` every time (fixed by the first add). Any refused
    input leaves the store as it was.
    """

    def __init__(
        self,
        window: int | None = None,
        *,
        theta_dim: int | None = None,
        theta_key: str = "theta",
        iteration_key: str = "iteration",
    ) -> None:
        if window is not None and (not isinstance(window, int) or window < 1):
            raise ValueError(f"window must be a positive int (K >= 1) or None; got {window!r}")
        if theta_dim is not None and (not isinstance(theta_dim, int) or theta_dim < 1):
            raise ValueError(f"theta_dim must be a positive int or None; got {theta_dim!r}")
        self.window = window
        self.theta_dim = theta_dim
        self.theta_key = theta_key
        self.iteration_key = iteration_key
        self._clear()

    # ------------------------------------------------------------------ state
    def _clear(self) -> None:
        self._storage: LazyTensorStorage | None = None
        self._capacity = 0
        self._start = 0
        self._len = 0
        self._groups: deque[tuple[int, int]] = deque()  # (iteration, number of records)
        self._batch_shape: tuple[int, ...] | None = None
        self._schema: dict[str, tuple[tuple[int, ...], torch.dtype]] | None = None

    def _snapshot(self) -> dict:
        # The storage is only written in its free slots after every check has passed, so the
        # pointers, the group list (copied: it is mutated in place) and the schema are the state.
        snapshot = dict(self.__dict__)
        snapshot["_groups"] = deque(self._groups)
        return snapshot

    def _restore(self, snapshot: dict) -> None:
        self.__dict__.clear()
        self.__dict__.update(snapshot)

    def __len__(self) -> int:
        """Number of records per trial in the window (n)."""
        return self._len

    @property
    def batch_shape(self) -> tuple[int, ...] | None:
        """``*B`` of the records (``None`` before the first add)."""
        return self._batch_shape

    @property
    def iterations(self) -> list[int]:
        """The iterations in the window, oldest first."""
        return [it for it, _ in self._groups]

    @property
    def schema(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]] | None:
        """Per-record shape and dtype of every key (``None`` before the first add)."""
        return None if self._schema is None else dict(self._schema)

    # ------------------------------------------------------------------ checks
    def _schema_of(self, records: TensorDictBase) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        schema = {}
        for key, value in records.items():
            if not isinstance(key, str) or not isinstance(value, torch.Tensor):
                raise StoreSchemaError(
                    f"records must be a flat TensorDict of tensors; got entry {key!r} of type "
                    f"{type(value).__name__}"
                )
            schema[key] = (tuple(value.shape[records.batch_dims :]), value.dtype)
        return schema

    def _check_theta(self, shape: tuple[int, ...], where: str) -> None:
        if self.theta_dim is None:
            return
        if len(shape) != 1 or shape[0] != self.theta_dim:
            raise StoreSchemaError(
                f"{where}: theta dimension mismatch: the store expects {self.theta_key!r} of "
                f"per-record shape ({self.theta_dim},), got {shape}"
            )

    def _check_schema(
        self,
        schema: Mapping[str, tuple[tuple[int, ...], torch.dtype]],
        batch_shape: tuple[int, ...],
        where: str,
    ) -> None:
        if self.iteration_key not in schema:
            raise StoreSchemaError(f"{where}: records lack the {self.iteration_key!r} key")
        if schema[self.iteration_key] != ((), torch.int64):
            shape, dtype = schema[self.iteration_key]
            raise StoreSchemaError(
                f"{where}: {self.iteration_key!r} must be one int64 per record; got per-record "
                f"shape {shape} and dtype {_dtype_name(dtype)}"
            )
        if self.theta_key in schema:
            self._check_theta(schema[self.theta_key][0], where)
        elif self.theta_dim is not None:
            raise StoreSchemaError(
                f"{where}: the store expects {self.theta_key!r} of per-record shape "
                f"({self.theta_dim},); the records have no {self.theta_key!r}"
            )
        if self._schema is None:
            return
        if batch_shape != self._batch_shape:
            raise StoreSchemaError(
                f"{where}: trial dimensions [*B] = {list(batch_shape)} differ from the store's "
                f"{list(self._batch_shape)}"
            )
        if set(schema) != set(self._schema):
            missing = sorted(set(self._schema) - set(schema))
            extra = sorted(set(schema) - set(self._schema))
            raise StoreSchemaError(
                f"{where}: keys differ from the store's schema: missing {missing}, unexpected "
                f"{extra}"
            )
        for key, (shape, dtype) in schema.items():
            want_shape, want_dtype = self._schema[key]
            if shape != want_shape or dtype != want_dtype:
                raise StoreSchemaError(
                    f"{where}: {key!r} has per-record shape {shape} and dtype "
                    f"{_dtype_name(dtype)}; the store holds shape {want_shape} and dtype "
                    f"{_dtype_name(want_dtype)}"
                )

    # ------------------------------------------------------------------ writing
    def add(self, records: TensorDictBase) -> None:
        """Append one iteration's records ``[*B, N]`` (all with the same ``iteration``).

        Raises:
            StoreSchemaError: another θ dimension, key set, per-record shape, dtype or ``*B``
                than the store holds; or ``iteration`` is not one int64 per record.
            ValueError: the records mix iterations, or come from an iteration older than the
                newest stored one.
        """
        if records.batch_dims < 1 or records.batch_size[-1] == 0:
            raise ValueError(
                f"records must have batch [*B, N] with N >= 1; got {tuple(records.batch_size)}"
            )
        batch_shape = tuple(records.batch_size[:-1])
        schema = self._schema_of(records)
        self._check_schema(schema, batch_shape, "add")
        its = records.get(self.iteration_key)
        iteration = int(its.reshape(-1)[0])
        if not bool((its == iteration).all()):
            raise ValueError(
                f"one add takes the records of one iteration; got iterations "
                f"{sorted(set(its.reshape(-1).tolist()))}"
            )
        if self._groups and iteration < self._groups[-1][0]:
            raise ValueError(
                f"iteration {iteration} is older than the newest stored iteration "
                f"{self._groups[-1][0]}"
            )
        snapshot = self._snapshot()
        try:
            self._append(records, batch_shape, schema, iteration)
        except BaseException:
            self._restore(snapshot)
            raise

    def _append(
        self,
        records: TensorDictBase,
        batch_shape: tuple[int, ...],
        schema: dict[str, tuple[tuple[int, ...], torch.dtype]],
        iteration: int,
    ) -> None:
        n = records.batch_size[-1]
        if self._schema is None:
            self._schema, self._batch_shape = schema, batch_shape
            if self.theta_dim is None and self.theta_key in schema:
                self.theta_dim = schema[self.theta_key][0][0]
        # Evict the iterations that fall out of the window once this one is in.
        if self.window is not None:
            while self._groups and self._groups[0][0] <= iteration - self.window:
                _, count = self._groups.popleft()
                self._start = (self._start + count) % max(self._capacity, 1)
                self._len -= count
        needed = self._len + n
        if needed > self._capacity:
            self._grow(needed, n)
        rows = records.movedim(-1, 0)  # [N, *B]: the storage's first dim indexes records
        index = (self._start + self._len + torch.arange(n)) % self._capacity
        self._storage.set(index, rows)
        self._len += n
        if self._groups and self._groups[-1][0] == iteration:
            self._groups[-1] = (iteration, self._groups[-1][1] + n)
        else:
            self._groups.append((iteration, n))

    def _grow(self, needed: int, n: int) -> None:
        """A new storage with room for ``needed`` records (K·N, or doubling), data in order."""
        if self.window is not None and self._capacity == 0:
            capacity = max(needed, self.window * n)
        else:
            capacity = max(needed, 2 * self._capacity, 16)
        old = self._read_rows() if self._len else None
        storage = LazyTensorStorage(capacity, ndim=1)
        if old is not None:
            storage.set(torch.arange(self._len), old)
        self._storage, self._capacity, self._start = storage, capacity, 0

    # ------------------------------------------------------------------ reading
    def _read_rows(self) -> TensorDictBase:
        index = (self._start + torch.arange(self._len)) % self._capacity
        return self._storage.get(index)

    def read(self) -> TensorDict:
        """The whole window, ``[*B, n]``, oldest record first (a copy)."""
        if self._len == 0:
            raise ValueError("the store is empty")
        return self._read_rows().movedim(0, -1).contiguous()

    # ------------------------------------------------------------------ save / load
    def state_dict(self) -> dict:
        """The window as a plain dict (tensors, strings, ints, lists: ``weights_only`` loadable);
        what :meth:`save` writes and checkpoints embed."""
        return {
            "format": _FORMAT,
            "version": _VERSION,
            "window": self.window,
            "theta_key": self.theta_key,
            "iteration_key": self.iteration_key,
            "theta_dim": self.theta_dim,
            "batch_shape": None if self._batch_shape is None else list(self._batch_shape),
            "schema": None
            if self._schema is None
            else {k: [list(s), _dtype_name(d)] for k, (s, d) in self._schema.items()},
            "groups": [[it, c] for it, c in self._groups],
            "data": {}
            if self._len == 0
            else {k: v for k, v in self._read_rows().items()},  # [n, *B, ...], chronological
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write the window to ``path`` atomically (temporary file, fsync, ``os.replace``)."""
        atomic_torch_save(self.state_dict(), path)

    def load(self, path: str | os.PathLike) -> None:
        """Replace the store's content by the file's.

        The file must match this store's θ dimension and, if this store already has a schema
        (from records or an earlier load), its keys, shapes, dtypes and ``*B``. This store's
        ``window`` applies: iterations of the file beyond the last K are dropped.

        Raises:
            StoreCorruptError: unreadable, truncated, not a store, another format version.
            StoreSchemaError: θ dimension or schema mismatch. The store is then unchanged.
        """
        path = Path(path)
        try:
            with open(path, "rb") as f:
                payload = torch.load(f, weights_only=True)
        except FileNotFoundError:
            raise
        except Exception as err:
            raise StoreCorruptError(
                f"{path}: not a readable pgpe_rl store file (truncated or corrupt): "
                f"{type(err).__name__}: {err}"
            ) from err
        self.load_state_dict(payload, where=str(path))

    def load_state_dict(self, payload: dict, where: str = "state_dict") -> None:
        """Replace the store's content by a :meth:`state_dict` (with the checks of :meth:`load`)."""
        path = where
        if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
            raise StoreCorruptError(f"{path}: not a pgpe_rl EpisodeStore file")
        if payload.get("version") != _VERSION:
            raise StoreCorruptError(
                f"{path}: store format version {payload.get('version')!r}; this code reads "
                f"version {_VERSION}"
            )
        try:
            file_schema = payload["schema"]
            groups = [(int(it), int(c)) for it, c in payload["groups"]]
            data = payload["data"]
            batch_shape = payload["batch_shape"]
            keys_ok = (
                payload["theta_key"] == self.theta_key
                and payload["iteration_key"] == self.iteration_key
            )
        except (KeyError, TypeError, ValueError) as err:
            raise StoreCorruptError(f"{path}: malformed store file: {err!r}") from err
        if not keys_ok:
            raise StoreSchemaError(
                f"{path}: the file names theta/iteration {payload['theta_key']!r}/"
                f"{payload['iteration_key']!r}; this store uses {self.theta_key!r}/"
                f"{self.iteration_key!r}"
            )
        if file_schema is None:  # an empty store without schema
            if self._schema is not None or (
                self.theta_dim is not None and payload["theta_dim"] not in (None, self.theta_dim)
            ):
                raise StoreSchemaError(f"{path}: the file holds an empty store without schema")
            self._clear()
            return
        schema = {k: (tuple(s), getattr(torch, d)) for k, (s, d) in file_schema.items()}
        batch_shape = tuple(batch_shape)
        where = f"load {path}"
        self._check_schema(schema, batch_shape, where)
        total = sum(c for _, c in groups)
        for key, (shape, dtype) in schema.items():
            value = data.get(key)
            want = (total, *batch_shape, *shape)
            if value is None or tuple(value.shape) != want or value.dtype != dtype:
                raise StoreCorruptError(
                    f"{path}: entry {key!r} does not match the file's own schema (expected "
                    f"shape {want}, dtype {_dtype_name(dtype)})"
                )
        snapshot = self._snapshot()
        try:
            self._clear()
            self._schema, self._batch_shape = schema, batch_shape
            if self.theta_dim is None and self.theta_key in schema:
                self.theta_dim = schema[self.theta_key][0][0]
            offset = 0
            for iteration, count in groups:
                rows = TensorDict(
                    {k: v[offset : offset + count] for k, v in data.items()},
                    batch_size=(count, *batch_shape),
                )
                self._append(rows.movedim(0, -1), batch_shape, schema, iteration)
                offset += count
        except BaseException:
            self._restore(snapshot)
            raise

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(window={self.window}, records={self._len}, "
            f"iterations={self.iterations}, batch_shape={self._batch_shape}, "
            f"theta_dim={self.theta_dim})"
        )

