"""The replay store: window, chronological order, trial dims, save/load, refusals."""

from __future__ import annotations

import os

import pytest
import torch
from tensordict import TensorDict

from pgpe_rl.collectors import collect_linear
from pgpe_rl.data import EpisodeStore, StoreCorruptError, StoreSchemaError
from pgpe_rl.envs import MountainCarEnv, MountainCarKernels


def records(iteration: int, n: int = 4, d: int = 3, batch: tuple[int, ...] = ()) -> TensorDict:
    """Records whose values encode (iteration, episode), so that order is visible."""
    full = (*batch, n)
    base = iteration * 1000 + torch.arange(n, dtype=torch.float64)
    if batch:
        base = base + 100 * torch.arange(batch[0], dtype=torch.float64).view(-1, 1)
    base = base.expand(full)
    return TensorDict(
        {
            "theta": base.unsqueeze(-1).expand(*full, d).clone(),
            "return": base.clone(),
            "sample_log_prob": -base,
            "sampler_eta": torch.zeros(*full, d, dtype=torch.float64),
            "sampler_tau": torch.ones(*full, d, dtype=torch.float64),
            "iteration": torch.full(full, iteration, dtype=torch.int64),
        },
        batch_size=full,
    )


def cat(tds):
    return torch.cat(tds, dim=-1)


def assert_equal(a, b):
    assert set(a.keys()) == set(b.keys())
    for key in a.keys():
        assert torch.equal(a[key], b[key]), key


def test_window_keeps_the_last_k_iterations_in_order_after_wrap_around():
    store = EpisodeStore(window=3)
    added = []
    for it in range(8):  # capacity 3·4 = 12 records: wraps around several times
        added.append(records(it))
        store.add(added[-1])
        assert store.iterations == list(range(max(0, it - 2), it + 1))
        assert_equal(store.read(), cat(added[-3:]))
    assert len(store) == 12
    assert store.read()["iteration"].tolist() == sorted(store.read()["iteration"].tolist())


def test_unbounded_window_keeps_everything_and_grows():
    store = EpisodeStore(window=None)
    added = [records(it, n=5) for it in range(30)]
    for r in added:
        store.add(r)
    assert len(store) == 150 and store.iterations == list(range(30))
    assert_equal(store.read(), cat(added))


def test_window_counts_iterations_by_value_and_accepts_varying_n():
    store = EpisodeStore(window=2)
    store.add(records(0, n=2))
    store.add(records(1, n=6))  # more records than the first capacity (2·2)
    store.add(records(1, n=1))  # same iteration again: joins it
    assert store.iterations == [0, 1]
    store.add(records(3, n=3))  # iteration 2 skipped: 0 and 1 fall out (window is 2, 3)
    assert store.iterations == [3]
    store.add(records(4, n=5))
    assert_equal(store.read(), cat([records(3, n=3), records(4, n=5)]))


def test_trial_dimensions_are_kept_in_front():
    store = EpisodeStore(window=2)
    added = [records(it, n=4, batch=(3,)) for it in range(4)]
    for r in added:
        store.add(r)
    out = store.read()
    assert out.batch_size == (3, 8)
    assert_equal(out, cat(added[-2:]))
    assert store.batch_shape == (3,)


def test_save_load_round_trip(tmp_path):
    store = EpisodeStore(window=3)
    for it in range(5):
        store.add(records(it, batch=(2,)))
    path = tmp_path / "store.pt"
    store.save(path)
    loaded = EpisodeStore(window=3)
    loaded.load(path)
    assert_equal(loaded.read(), store.read())
    assert loaded.iterations == store.iterations and loaded.theta_dim == 3
    # both continue identically (cursor and window restored)
    for s in (store, loaded):
        s.add(records(5, batch=(2,)))
    assert_equal(loaded.read(), store.read())
    # the file loads with weights_only=True: no pickled objects
    payload = torch.load(path, weights_only=True)
    assert payload["version"] == 1
    assert not list(tmp_path.glob("*.tmp")), "temporary file left behind"


def test_loading_applies_this_stores_window(tmp_path):
    store = EpisodeStore(window=None)
    for it in range(6):
        store.add(records(it))
    store.save(tmp_path / "s.pt")
    small = EpisodeStore(window=2)
    small.load(tmp_path / "s.pt")
    assert small.iterations == [4, 5]
    assert_equal(small.read(), cat([records(4), records(5)]))


def test_theta_dimension_mismatch_names_both_shapes_and_changes_nothing(tmp_path):
    other = EpisodeStore()
    other.add(records(0, d=5))
    other.save(tmp_path / "d5.pt")

    store = EpisodeStore(window=4, theta_dim=3)
    store.add(records(0))
    before = store.read()
    with pytest.raises(StoreSchemaError, match=r"\(3,\).*\(5,\)"):
        store.load(tmp_path / "d5.pt")
    with pytest.raises(StoreSchemaError, match=r"\(3,\).*\(5,\)"):
        store.add(records(1, d=5))
    assert_equal(store.read(), before)
    assert store.iterations == [0]
    # a fresh store that expects d = 3 refuses the file too
    with pytest.raises(StoreSchemaError, match="theta dimension mismatch"):
        EpisodeStore(theta_dim=3).load(tmp_path / "d5.pt")


def test_schema_mismatch_is_refused_and_changes_nothing(tmp_path):
    store = EpisodeStore(window=4)
    store.add(records(0))
    before = store.read()
    missing = records(1).exclude("sample_log_prob")
    with pytest.raises(StoreSchemaError, match=r"missing \['sample_log_prob'\]"):
        store.add(missing)
    wrong_dtype = records(1)
    wrong_dtype["return"] = wrong_dtype["return"].float()
    with pytest.raises(StoreSchemaError, match="'return'.*float32.*float64"):
        store.add(wrong_dtype)
    with pytest.raises(StoreSchemaError, match=r"\[\*B\] = \[2\]"):
        store.add(records(1, batch=(2,)))
    with pytest.raises(ValueError, match="older than"):
        store.add(records(-1))
    mixed = cat([records(1, n=2), records(2, n=2)])
    with pytest.raises(ValueError, match="one iteration"):
        store.add(mixed)
    # a file with another schema
    other = EpisodeStore()
    other.add(missing)
    other.save(tmp_path / "other.pt")
    with pytest.raises(StoreSchemaError, match="keys differ"):
        store.load(tmp_path / "other.pt")
    assert_equal(store.read(), before)
    assert store.iterations == [0] and len(store) == 4


def test_truncated_or_foreign_file_gives_a_corrupt_file_error(tmp_path):
    store = EpisodeStore()
    store.add(records(0))
    path = tmp_path / "s.pt"
    store.save(path)
    blob = path.read_bytes()
    target = EpisodeStore()
    target.add(records(0, n=2))
    before = target.read()
    for name, content in [("half.pt", blob[: len(blob) // 2]), ("empty.pt", b""),
                          ("junk.pt", b"not a store")]:
        (tmp_path / name).write_bytes(content)
        with pytest.raises(StoreCorruptError, match="truncated or corrupt"):
            target.load(tmp_path / name)
    torch.save({"format": "something else"}, tmp_path / "foreign.pt")
    with pytest.raises(StoreCorruptError, match="not a pgpe_rl EpisodeStore"):
        target.load(tmp_path / "foreign.pt")
    payload = torch.load(path, weights_only=True)
    payload["version"] = 99
    torch.save(payload, tmp_path / "future.pt")
    with pytest.raises(StoreCorruptError, match="version 99"):
        target.load(tmp_path / "future.pt")
    assert_equal(target.read(), before)


def test_a_crash_during_save_leaves_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "s.pt"
    store = EpisodeStore()
    store.add(records(0))
    store.save(path)
    good = path.read_bytes()
    store.add(records(1))

    def crash(obj, f, *args, **kwargs):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError, match="disk full"):
        store.save(path)
    assert path.read_bytes() == good
    assert os.listdir(tmp_path) == ["s.pt"]


def test_invalid_window():
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="window"):
            EpisodeStore(window=bad)
    with pytest.raises(ValueError, match="empty"):
        EpisodeStore().read()


def test_collected_records_go_in_and_come_back():
    m, n, d = 2, 3, 12
    store = EpisodeStore(window=2, theta_dim=d)
    eta, tau = torch.zeros(m, d), torch.ones(m, d)
    batches = []
    for it in range(3):
        theta = torch.randn(m, n, d, generator=torch.Generator().manual_seed(it))
        batch = collect_linear(MountainCarEnv(m * n), MountainCarKernels(), theta, horizon=10,
                               gamma=0.95, iteration=it, eta=eta, tau=tau)
        store.add(batch.records)
        batches.append(batch.records)
    out = store.read()
    assert out.batch_size == (m, 2 * n)
    assert_equal(out, cat(batches[-2:]))
