"""The replay store of per-episode records: a torchrl ``TensorDictReplayBuffer`` (§4.2).

Sample reuse (IW-PGPE, §4.2.1; truncated reuse of the last 5 iterations, §4.3.3) needs every
record of the last K iterations, with the sampler ρ′ that drew each: one record per episode, in
the schema of ``docs/DESIGN.md`` (``theta``, ``return``, ``sample_log_prob``, ``sampler_*``,
``iteration``; the trajectory under ``trajectory`` for the PGPE family, ``features``/``action``
for the REINFORCE family).

:class:`EpisodeStore` is a ``TensorDictReplayBuffer`` over a ``LazyTensorStorage`` (or a
``LazyMemmapStorage`` under ``memmap_dir``, for stores larger than memory) whose writer is
:class:`~pgpe_rl.data.window.IterationWindowWriter` (the last K iterations by value, in a ring
whose chronological order it knows) and whose sampler is
:class:`~pgpe_rl.data.window.WindowSampler` (M records of the window without replacement). So a
TorchRL collector writes into it directly (``Collector(..., replay_buffer=store)``), and
``extend``/``sample``/``dumps``/``loads`` are torchrl's.

Layout: the storage's first dimension indexes records; the remaining batch dimensions are the
trials ``[*B]``. ``extend`` takes records first, ``[M, *B]`` (what a collector writes: a flat
``[M]`` batch for ``*B = ()``); :meth:`EpisodeStore.add` takes one iteration trials first,
``[*B, N]``, stores it as ``[N, *B]``; :meth:`~EpisodeStore.read` and
:meth:`~EpisodeStore.sample` give ``[*B, n]``, oldest record first.

Memory, per record (8-byte floats; trajectories in the env's dtype, float32 for our tasks): θ,
η′, τ′ of d numbers each, the return, log q and the iteration make 8·(3d + 3) bytes; the
trajectory (observation ``[T, o]``, action ``[T, k]``, reward ``[T]``) adds 4·T·(o + k + 1).
For the 9-DoF reach (d = 162, T = 100, o = 18, k = 9) that is 3.9 kB without and 15.1 kB with
the trajectory: 10⁵ records take 0.39 GB or 1.51 GB (``benchmarks/store_memory.py``). PGPE's
losses read only θ, the return and the sampler; ``keep_trajectories=False`` drops ``trajectory``
on the way in.

Save/load: :meth:`~EpisodeStore.save` writes one ``torch.save`` file (tensors, strings, ints and
lists only, so ``torch.load(weights_only=True)`` reads it) atomically: temporary file in the same
directory, fsync, ``os.replace``, fsync of the directory; checkpoints embed
:meth:`~EpisodeStore.state_dict`. torchrl's ``dumps``/``loads`` (a directory of memory-mapped
files) also work, but write in place: a crash during ``dumps`` leaves a broken directory.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from tensordict.utils import NestedKey
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from pgpe_rl._io import atomic_torch_save
from pgpe_rl.checkpoint import content_digest
from pgpe_rl.data.window import IterationWindowWriter, WindowSampler
from pgpe_rl.estimators._checks import check_finite

__all__ = ["EpisodeStore", "StoreCorruptError", "StoreSchemaError"]

_FORMAT = "pgpe_rl.EpisodeStore"
_VERSION = 2  # 2: nested keys (the trajectory), schema as a list; 1 had flat keys only
_CHECKSUM = "checksum"  # a saved file's digest of its content (not part of state_dict)


def _check_finite_records(records: TensorDictBase, where: str) -> None:
    """Refuse a record whose θ, return or other per-record float entry (not the trajectory's
    steps) is NaN or ±inf: before session 44 the store took it and every loss over the window
    then raised until it left the window. The store is unchanged."""
    for key, value in records.items():
        if not is_tensor_collection(value) and value.is_floating_point():
            check_finite(f"{where}: the records' {key!r} (the store keeps only finite records)", value)


def _check_file_digest(payload: dict, path: Path, known: set[str]) -> None:
    """A saved store file's content against its ``"checksum"`` (:meth:`EpisodeStore.save`).
    ``known``: the entries a file may hold (:meth:`EpisodeStore._header`'s, the data, the RNG and
    the checksum); an unknown one is damage (a flipped byte in the key "checksum" would otherwise
    pass as a file from before the checksum)."""
    unknown = sorted(str(k) for k in payload if k not in known)
    if unknown:
        raise StoreCorruptError(f"{path}: corrupt store file: unknown entries {unknown}")
    stored = payload.pop(_CHECKSUM, None)
    if stored is None:
        return  # written before stores carried a checksum
    try:
        actual = content_digest(payload)
    except TypeError as err:
        raise StoreCorruptError(f"{path}: corrupt store file: {err}") from err
    if stored != actual:
        raise StoreCorruptError(
            f"{path}: corrupt store file: its content does not match its checksum (stored {stored}, computed {actual})"
        )

Schema = dict[NestedKey, tuple[tuple[int, ...], torch.dtype]]


_STATISTICS = ("features_gram", "features_action", "action_sq")


def _add_trajectory_statistics(schema: Schema, entries: dict) -> tuple[Schema, dict]:
    """REINFORCE records saved before they carried their trajectory statistics (issue 15) get
    them on load, computed as the collector computes them, so that an older checkpoint resumes
    and the new records it collects match the schema."""
    if "features" not in entries or "action" not in entries or any(k in schema for k in _STATISTICS):
        return schema, entries
    from pgpe_rl.estimators.reinforce import trajectory_statistics

    stats = trajectory_statistics(entries["action"].to(torch.float64), entries["features"].to(torch.float64))
    entries = {**entries, "features_gram": stats.gram, "features_action": stats.features_action,
               "action_sq": stats.action_sq}
    nb = entries["features"].ndim - 2  # [total, *B] then [T, ℓ]
    schema = {**schema, **{k: (tuple(entries[k].shape[nb:]), torch.float64) for k in _STATISTICS}}
    return schema, entries


class StoreSchemaError(ValueError):
    """Records or a loaded file do not match the store's θ dimension, keys, shapes or dtypes."""


class StoreCorruptError(ValueError):
    """A store file cannot be read (truncated, not a store, or from another format version)."""


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def _nested_batch_dims(rows: TensorDictBase) -> list:
    """``[[key path, extra dims], ...]``: each nested TensorDict's batch dims beyond its parent's."""
    out = []
    for key in rows.keys(include_nested=True):
        value = rows.get(key)
        if is_tensor_collection(value):
            parent = rows if isinstance(key, str) or len(key) == 1 else rows.get(key[:-1])
            out.append([_key_path(key), value.batch_dims - parent.batch_dims])
    return out


def _set_nested_batch_dims(rows: TensorDictBase, dims: list | None) -> None:
    """Give the nested entries of rows built from flat leaves their batch dims back: those of
    :func:`_nested_batch_dims` where the file recorded them, else (a file written before session
    41) the dims all their leaves share. Before, a loaded trajectory had batch [n, *B] where the
    saved one had [n, *B, T]: equal leaves, and a comparison of the two raised."""
    if dims is None:
        for key in sorted((k for k in rows.keys(include_nested=True) if is_tensor_collection(rows.get(k))),
                          key=lambda k: 1 if isinstance(k, str) else len(k)):
            rows.get(key).auto_batch_size_()
        return
    for path, extra in sorted(dims, key=lambda d: len(d[0])):
        key = _key_of(list(path))
        if key not in rows.keys(include_nested=True):
            continue  # dropped on load (keep_trajectories=False)
        value = rows.get(key)
        parent = rows if len(path) == 1 else rows.get(_key_of(list(path[:-1])))
        leaf = next(iter(value.values(include_nested=True, leaves_only=True)), None)
        if leaf is not None:  # an entry without leaves keeps the batch it has
            value.batch_size = leaf.shape[: parent.batch_dims + int(extra)]


def _key_path(key: NestedKey) -> list[str]:
    return [key] if isinstance(key, str) else list(key)


def _key_of(path: list[str]) -> NestedKey:
    return path[0] if len(path) == 1 else tuple(path)


def _nested_get(data: Mapping, key: NestedKey) -> Any:
    for part in _key_path(key):
        if not isinstance(data, Mapping) or part not in data:
            return None
        data = data[part]
    return data


class EpisodeStore(TensorDictReplayBuffer):
    """Records of the last K iterations, read back in chronological order.

    Args:
        window: K ≥ 1, the number of most recent iterations kept (by value of ``iteration``:
            after adding iteration i the store holds the records with iteration > i − K); ``None``
            keeps everything.
        theta_dim: the expected d of ``theta`` (``None``: taken from the first records). Records or
            a file with another d are refused.
        theta_key, iteration_key: key names of θ and of the iteration.
        keep_trajectories: keep each record's ``trajectory_key`` entry (the episode's observations,
            actions and rewards); ``False`` drops it on the way in (PGPE's losses do not read it;
            the module docstring gives the memory either way).
        trajectory_key: the entry ``keep_trajectories`` refers to.
        memmap_dir: ``None`` keeps the records in memory (``LazyTensorStorage``); a directory puts
            them in memory-mapped files in a fresh subdirectory of it (``LazyMemmapStorage``),
            removed when the store grows, is emptied or is garbage-collected: a scratch area, not
            a save (use :meth:`save`).
        generator: the source of :meth:`sample`'s draws (``None``: torch's global RNG); its state
            is saved with the store.

    Each :meth:`add` takes the records of one iteration, a TensorDict ``[*B, N]``, and
    :meth:`extend` a batch of records ``[M, *B]`` in chronological order, with the same keys,
    per-record shapes, dtypes and ``*B`` every time (fixed by the first write). Any refused input
    leaves the store as it was.

    ``len(store)`` is n, the records per trial in the window; ``store[i]`` indexes the window
    oldest first (records first, ``[.., *B]``, torchrl's layout; ``store[:]`` holds no evicted
    record, unlike a torchrl buffer's storage order).
    """

    def __init__(
        self,
        window: int | None = None,
        *,
        theta_dim: int | None = None,
        theta_key: str = "theta",
        iteration_key: str = "iteration",
        keep_trajectories: bool = True,
        trajectory_key: str = "trajectory",
        memmap_dir: str | os.PathLike | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        if window is not None and (isinstance(window, bool) or not isinstance(window, int) or window < 1):
            raise ValueError(f"window must be a positive int (K >= 1) or None; got {window!r}")
        if theta_dim is not None and (isinstance(theta_dim, bool) or not isinstance(theta_dim, int) or theta_dim < 1):
            raise ValueError(f"theta_dim must be a positive int or None; got {theta_dim!r}")
        if not isinstance(keep_trajectories, bool):
            raise ValueError(f"keep_trajectories must be a bool; got {keep_trajectories!r}")
        self.window = window
        self.theta_dim = theta_dim
        self._theta_dim_given = theta_dim  # what empty() goes back to (a d read from records is schema)
        self.theta_key = theta_key
        self.iteration_key = iteration_key
        self.keep_trajectories = keep_trajectories
        self.trajectory_key = trajectory_key
        self.memmap_dir = None if memmap_dir is None else os.fspath(memmap_dir)
        self._schema: Schema | None = None
        self._batch_shape: tuple[int, ...] | None = None
        writer = IterationWindowWriter(window, iteration_key=iteration_key)
        super().__init__(
            storage=self._new_storage(1), writer=writer, sampler=WindowSampler(writer), generator=generator
        )

    # ------------------------------------------------------------------ storage
    def _new_storage(self, capacity: int) -> LazyTensorStorage:
        if self.memmap_dir is None:
            return LazyTensorStorage(capacity, ndim=1)
        os.makedirs(self.memmap_dir, exist_ok=True)
        scratch = tempfile.mkdtemp(prefix="storage_", dir=self.memmap_dir)
        return LazyMemmapStorage(capacity, scratch_dir=scratch, ndim=1, existsok=True, auto_cleanup=True)

    def _install(self, storage: LazyTensorStorage) -> None:
        self.set_storage(storage)
        storage.attach(self)
        storage._rng = self._rng
        self._writer.register_storage(storage)

    @staticmethod
    def _retire(storage: LazyTensorStorage) -> None:
        if isinstance(storage, LazyMemmapStorage):
            storage.cleanup()

    def _reserve(self, needed: int, first: int) -> None:
        """Room for ``needed`` records: a new storage of K·N (N = ``first``, the records of the
        first iteration) or of twice the old size, holding the window in slots 0 … n−1."""
        capacity = self._writer.capacity if self._storage.initialized else 0
        if needed <= capacity:
            return
        if self.window is not None and capacity == 0:
            capacity = max(needed, self.window * first)
        else:
            capacity = max(needed, 2 * capacity, 16)
        rows = self._storage.get(self._writer.window_index()) if len(self) else None
        storage = self._new_storage(capacity)
        if rows is not None:
            storage.set(torch.arange(len(self)), rows)
        self._install(storage)
        self._writer.rebase()

    # ------------------------------------------------------------------ state
    def _snapshot(self) -> dict:
        return {
            "storage": self._storage,
            "storage_len": self._storage._len,
            "writer": self._writer.state_dict(),
            "schema": self._schema,
            "batch_shape": self._batch_shape,
            "theta_dim": self.theta_dim,
        }

    def _restore(self, snapshot: dict) -> None:
        if self._storage is not snapshot["storage"]:
            self._retire(self._storage)
            self._install(snapshot["storage"])
        self._storage._len = snapshot["storage_len"]
        self._writer.load_state_dict(snapshot["writer"])
        self._schema, self._batch_shape = snapshot["schema"], snapshot["batch_shape"]
        self.theta_dim = snapshot["theta_dim"]

    def _clear(self) -> None:
        old = self._storage
        self._install(self._new_storage(1))
        self._retire(old)
        self._writer._empty()
        self._schema = self._batch_shape = None

    def empty(self, empty_write_count: bool = True) -> None:
        """Drop every record and the schema, the θ dimension read from the first records included
        (a ``theta_dim`` given to the constructor stays)."""
        self._clear()
        self.theta_dim = getattr(self, "_theta_dim_given", None)

    def __len__(self) -> int:
        """Number of records per trial in the window (n)."""
        return len(self._writer)

    @property
    def batch_shape(self) -> tuple[int, ...] | None:
        """``*B`` of the records (``None`` before the first add)."""
        return self._batch_shape

    @property
    def iterations(self) -> list[int]:
        """The iterations in the window, oldest first."""
        return self._writer.iterations

    @property
    def schema(self) -> Schema | None:
        """Per-record shape and dtype of every key (``None`` before the first add)."""
        return None if self._schema is None else dict(self._schema)

    @property
    def nbytes(self) -> int:
        """Bytes of the storage's tensors (all its slots: the capacity, not only the window)."""
        if not self._storage.initialized:
            return 0
        return sum(t.numel() * t.element_size() for t in self._storage._storage.values(True, True))

    # ------------------------------------------------------------------ checks
    def _schema_of(self, records: TensorDictBase) -> Schema:
        schema = {}
        for key, value in records.items(include_nested=True, leaves_only=True):
            if not isinstance(value, torch.Tensor):
                raise StoreSchemaError(
                    f"records must be a TensorDict of tensors; got entry {key!r} of type "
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

    def _check_schema(self, schema: Schema, batch_shape: tuple[int, ...], where: str) -> None:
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
            missing = sorted(set(self._schema) - set(schema), key=str)
            extra = sorted(set(schema) - set(self._schema), key=str)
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

    def _incoming(self, records: TensorDictBase) -> TensorDictBase:
        """A shallow copy without torchrl's ``index`` and, unless kept, the trajectory, detached:
        the store holds data, never an autograd graph (a θ drawn by reparameterisation from a
        parameter would otherwise chain every iteration's graph into the storage)."""
        if not isinstance(records, TensorDictBase):
            raise TypeError(f"records must be a TensorDict; got {type(records).__name__}")
        drop = ["index"] if self.keep_trajectories else ["index", self.trajectory_key]
        return records.exclude(*drop).detach()

    # ------------------------------------------------------------------ writing
    def add(self, records: TensorDictBase) -> None:
        """Append one iteration's records ``[*B, N]`` (all with the same ``iteration``).

        (Unlike ``ReplayBuffer.add``, which takes one item: a batch of records goes through
        :meth:`extend`, records first.)

        Raises:
            StoreSchemaError: another θ dimension, key set, per-record shape, dtype or ``*B``
                than the store holds; or ``iteration`` is not one int64 per record.
            ValueError: the records mix iterations, or come from an iteration older than the
                newest stored one.
        """
        records = self._incoming(records)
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
        _check_finite_records(records, "add")
        self._write(records.movedim(-1, 0), schema, batch_shape)  # [N, *B]: records first

    def extend(self, tensordicts: TensorDictBase, *, update_priority: bool | None = None) -> torch.Tensor:
        """Append records ``[M, *B]`` (records first, as a torchrl collector writes them), in
        chronological order; returns their storage slots. Same checks as :meth:`add`; the input
        is not modified (torchrl's buffer would write an ``index`` entry into it)."""
        records = self._incoming(tensordicts)
        if records.batch_dims < 1 or records.batch_size[0] == 0:
            raise ValueError(
                f"extend takes records [M, *B] with M >= 1; got {tuple(records.batch_size)}"
            )
        batch_shape = tuple(records.batch_size[1:])
        schema = self._schema_of(records)
        self._check_schema(schema, batch_shape, "extend")
        _check_finite_records(records, "extend")
        return self._write(records, schema, batch_shape)

    def _write(self, rows: TensorDictBase, schema: Schema, batch_shape: tuple[int, ...]) -> torch.Tensor:
        its = self._writer.row_iterations(rows)  # refuses records out of chronological order
        needed = self._writer.required_capacity(its)
        first = int((its == its[0]).sum())
        snapshot = self._snapshot()
        try:
            if self._schema is None:
                self._schema, self._batch_shape = schema, batch_shape
                if self.theta_dim is None and self.theta_key in schema:
                    self.theta_dim = schema[self.theta_key][0][0]
            self._reserve(needed, first)
            index = super().extend(rows, update_priority=False)
        except BaseException:
            self._restore(snapshot)
            raise
        if snapshot["storage"] is not self._storage:
            self._retire(snapshot["storage"])
        return index

    # ------------------------------------------------------------------ reading
    def _rows(self) -> TensorDictBase:
        return self._storage.get(self._writer.window_index())

    def read(self, keys: Sequence[NestedKey] | None = None) -> TensorDict:
        """The whole window, ``[*B, n]``, oldest record first (a copy); with ``keys``, of those
        entries only (what a loss reads: the trajectories are then not copied). A key the records
        lack raises ``KeyError`` naming it."""
        if len(self) == 0:
            raise ValueError("the store is empty")
        if keys is None:
            return self._rows().movedim(0, -1).contiguous()
        index = self._writer.window_index()
        data = self._storage._storage  # the storage's TensorDict (capacity rows): a view, no copy
        missing = [k for k in keys if k not in data.keys(include_nested=True)]
        if missing:
            raise KeyError(f"the store's records have no entry {missing[0]!r} (they hold {sorted(map(str, data.keys()))})")
        return data.select(*keys)[index].movedim(0, -1).contiguous()

    def sample(self, batch_size: int | None = None, return_info: bool = False, **kwargs: Any) -> Any:
        """M records of the window, ``[*B, M]``, uniformly without replacement, oldest first (each
        call an independent draw from the store's generator), with torchrl's ``index`` entry (the
        storage slots)."""
        if len(self) == 0:
            raise ValueError("the store is empty")
        data, info = super().sample(batch_size, return_info=True, **kwargs)
        data = data.movedim(0, -1).contiguous()
        return (data, info) if return_info else data

    def __getitem__(self, index: Any) -> Any:
        if isinstance(index, str) or (isinstance(index, tuple) and index and all(isinstance(i, str) for i in index)):
            return self[:][index]
        if len(self) == 0:
            raise IndexError("the store is empty")
        return self._storage.get(self._writer.window_index()[index])

    def __setitem__(self, index: Any, value: Any) -> None:
        raise TypeError("records are written through add() or extend(), not by index")

    # ------------------------------------------------------------------ save / load
    def _header(self) -> dict:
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
            else [[_key_path(k), list(s), _dtype_name(d)] for k, (s, d) in self._schema.items()],
            "groups": [[it, c] for it, c in self._writer._groups],
            # the batch dims of each nested entry beyond the records' [n, *B] (a trajectory's T):
            # the flat leaves do not say them
            "nested_batch_dims": None if len(self) == 0 else _nested_batch_dims(self._storage._storage),
        }

    def state_dict(self) -> dict:
        """The window as a plain dict (tensors, strings, ints, lists: ``weights_only`` loadable);
        what :meth:`save` writes and checkpoints embed."""
        return {
            **self._header(),
            # [n, *B, ...], chronological; nested entries (the trajectory) as nested dicts
            "data": {} if len(self) == 0 else self._rows().to_dict(),
            "rng": None if self._rng is None else self._rng.get_state(),
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write the window to ``path`` atomically (temporary file, fsync, ``os.replace``), with a
        SHA-256 digest of its content (``"checksum"``, :func:`pgpe_rl.checkpoint.content_digest`)
        that :meth:`load` checks: a flipped byte in the records' data, which ``torch.load`` does
        not notice, is refused instead of read as other records."""
        state = self.state_dict()
        state[_CHECKSUM] = content_digest(state)
        atomic_torch_save(state, path)

    def load(self, path: str | os.PathLike) -> None:
        """Replace the store's content by the file's.

        The file must match this store's θ dimension and, if this store already has a schema
        (from records or an earlier load), its keys, shapes, dtypes and ``*B``. This store's
        ``window`` applies: iterations of the file beyond the last K are dropped; so does
        ``keep_trajectories``.

        Raises:
            StoreCorruptError: unreadable, truncated, not a store, another format version, content
                that does not match the file's checksum (files :meth:`save` wrote before the
                checksum, which have none, are read without it).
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
        if isinstance(payload, dict) and payload.get("format") == _FORMAT and payload.get("version") == _VERSION:
            known = {*self._header(), "data", "rng", _CHECKSUM}
            _check_file_digest(payload, path, known)  # (another version: load_state_dict says which)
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
            rng = payload.get("rng")
            keys_ok = (
                payload["theta_key"] == self.theta_key
                and payload["iteration_key"] == self.iteration_key
            )
            schema = None if file_schema is None else {
                _key_of(list(k)): (tuple(s), getattr(torch, d)) for k, s, d in file_schema
            }
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise StoreCorruptError(f"{path}: malformed store file: {err!r}") from err
        if not keys_ok:
            raise StoreSchemaError(
                f"{path}: the file names theta/iteration {payload['theta_key']!r}/"
                f"{payload['iteration_key']!r}; this store uses {self.theta_key!r}/"
                f"{self.iteration_key!r}"
            )
        if schema is None:  # an empty store without schema
            if self._schema is not None or (
                self.theta_dim is not None and payload["theta_dim"] not in (None, self.theta_dim)
            ):
                raise StoreSchemaError(f"{path}: the file holds an empty store without schema")
            self._clear()
            self._load_rng(rng)
            return
        if not self.keep_trajectories:
            schema = {k: v for k, v in schema.items() if _key_path(k)[0] != self.trajectory_key}
        batch_shape = tuple(batch_shape)
        self._check_schema(schema, batch_shape, f"load {path}")
        total = sum(c for _, c in groups)
        entries = {}
        for key, (shape, dtype) in schema.items():
            value = _nested_get(data, key)
            want = (total, *batch_shape, *shape)
            if not isinstance(value, torch.Tensor) or tuple(value.shape) != want or value.dtype != dtype:
                raise StoreCorruptError(
                    f"{path}: entry {key!r} does not match the file's own schema (expected "
                    f"shape {want}, dtype {_dtype_name(dtype)})"
                )
            entries[key] = value
        schema, entries = _add_trajectory_statistics(schema, entries)
        rows = TensorDict(batch_size=(total, *batch_shape))
        for key, value in entries.items():
            rows.set(key, value)
        _set_nested_batch_dims(rows, payload.get("nested_batch_dims"))
        its = rows.get(self.iteration_key).reshape(total, -1)[:, 0] if total else None
        if its is not None:
            values, counts = torch.unique_consecutive(its, return_counts=True)
            if list(zip(values.tolist(), counts.tolist(), strict=True)) != groups:
                raise StoreCorruptError(f"{path}: the iterations of the records do not match the file's groups")
        snapshot = self._snapshot()
        try:
            self._writer._empty()
            self._schema = self._batch_shape = None
            if total:
                self._write(rows, schema, batch_shape)
            else:
                self._schema, self._batch_shape = schema, batch_shape
            self._load_rng(rng)
        except BaseException:
            self._restore(snapshot)
            raise

    def _load_rng(self, rng: torch.Tensor | None) -> None:
        if rng is None:
            return
        generator = self._rng if self._rng is not None else torch.Generator()
        generator.set_state(rng)
        self.set_rng(generator)

    def dumps(self, path: str | os.PathLike) -> None:
        """torchrl's directory format (memory-mapped storage, writer, sampler and RNG state) plus
        ``episode_store.json`` (the schema). Not atomic: for a crash-safe copy use :meth:`save`."""
        path = Path(path).absolute()
        path.mkdir(parents=True, exist_ok=True)
        if len(self):
            super().dumps(path)
        with open(path / "episode_store.json", "w") as f:
            json.dump(self._header(), f)

    def loads(self, path: str | os.PathLike) -> None:
        """Read a :meth:`dumps` directory (with the checks and the window of :meth:`load`)."""
        path = Path(path).absolute()
        try:
            with open(path / "episode_store.json") as f:
                header = json.load(f)
            data, rng = {}, None
            if header.get("groups"):
                storage = TensorDict.load_memmap(path / "storage")
                with open(path / "writer" / "metadata.json") as f:
                    ring = json.load(f)
                slots = (ring["start"] + torch.arange(ring["len"])) % storage.batch_size[0]
                data = storage[slots].to_dict()
                if (path / "rng_state").exists():
                    rng = TensorDict.load_memmap(path / "rng_state")["rng_state"].clone()
        except FileNotFoundError:
            raise
        except Exception as err:
            raise StoreCorruptError(
                f"{path}: not a readable pgpe_rl store directory: {type(err).__name__}: {err}"
            ) from err
        self.load_state_dict({**header, "data": data, "rng": rng}, where=str(path))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(window={self.window}, records={len(self)}, "
            f"iterations={self.iterations}, batch_shape={self._batch_shape}, "
            f"theta_dim={self.theta_dim}, keep_trajectories={self.keep_trajectories}, "
            f"storage={type(self._storage).__name__}({self._writer.capacity}))"
        )
