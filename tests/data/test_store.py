"""The replay store: window, chronological order, trial dims, save/load, refusals."""

from __future__ import annotations

import os

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage

from pgpe_rl.collectors import collect_linear, discounted_return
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
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key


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
    assert payload["version"] == 2
    assert not list(tmp_path.glob("*.tmp")), "temporary file left behind"


@pytest.mark.parametrize("n", [1, 2])
def test_a_store_of_one_or_two_records_round_trips(tmp_path, n):
    """The smallest stores (N = 1: one episode per iteration) keep their records through
    save/load, as a larger one does."""
    store = EpisodeStore(window=None)
    store.add(records(0, n=n))
    assert len(store) == n
    store.save(tmp_path / "s.pt")
    loaded = EpisodeStore(window=None)
    loaded.load(tmp_path / "s.pt")
    assert len(loaded) == n and loaded.iterations == [0]
    assert_equal(loaded.read(), store.read())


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


# ---------------------------------------------------------------------------- trajectories
def pgpe_batch(it: int, m: int = 2, n: int = 3, horizon: int = 10):
    d = 12
    eta, tau = torch.zeros(m, d, dtype=torch.float64), torch.ones(m, d, dtype=torch.float64)
    theta = torch.randn(m, n, d, generator=torch.Generator().manual_seed(it), dtype=torch.float64)
    return collect_linear(MountainCarEnv(m * n, seed=it), MountainCarKernels(), theta,
                          horizon=horizon, gamma=0.95, iteration=it, eta=eta, tau=tau)


def test_pgpe_records_hold_theta_and_their_trajectory():
    store = EpisodeStore(window=2, theta_dim=12)
    batches = [pgpe_batch(it) for it in range(3)]
    for b in batches:
        store.add(b.records)
    out = store.read()
    assert out.batch_size == (2, 6)
    traj = out["trajectory"]
    assert traj["observation"].shape == (2, 6, 10, 2) and traj["action"].shape == (2, 6, 10, 1)
    assert traj["reward"].shape == (2, 6, 10) and traj["reward"].dtype == torch.float32
    # the stored trajectory is the episode θ produced: its rewards give the stored return
    expected = torch.cat([b.trajectories["next", "reward"][..., 0] for b in batches[-2:]], -2)
    assert torch.equal(traj["reward"], expected)
    torch.testing.assert_close(out["return"], discounted_return(traj["reward"].double(), 0.95))
    obs = torch.cat([b.trajectories["observation"] for b in batches[-2:]], -3)
    assert torch.equal(traj["observation"], obs)
    assert torch.equal(out["theta"], torch.cat([b.records["theta"] for b in batches[-2:]], -2))


def test_keep_trajectories_false_drops_them_and_the_memory():
    with_t, without = EpisodeStore(window=2), EpisodeStore(window=2, keep_trajectories=False)
    for it in range(3):
        records = pgpe_batch(it).records
        with_t.add(records)
        without.add(records)
        assert "trajectory" in records.keys()  # the caller's records are not touched
    assert "trajectory" in with_t.read().keys() and "trajectory" not in without.read().keys()
    assert_equal(with_t.read().exclude("trajectory"), without.read())
    # per record: θ, η′, τ′ (3·12 float64), return, log q, iteration (3·8 bytes); the trajectory
    # adds T·(2 + 1 + 1) float32
    slots = 2 * 3 * 2  # K·N records of 2 trials
    assert without.nbytes == slots * (3 * 12 * 8 + 3 * 8)
    assert with_t.nbytes - without.nbytes == slots * 10 * (2 + 1 + 1) * 4
    # a file with trajectories loads into a store that does not keep them
    trimmed = EpisodeStore(window=2, keep_trajectories=False)
    trimmed.load_state_dict(with_t.state_dict())
    assert_equal(trimmed.read(), without.read())
    with pytest.raises(ValueError, match="keep_trajectories"):
        EpisodeStore(keep_trajectories="no")


def test_nested_schema_mismatch_names_the_nested_key():
    store = EpisodeStore()
    store.add(pgpe_batch(0).records)
    bad = pgpe_batch(1).records
    bad.set(("trajectory", "reward"), bad.get(("trajectory", "reward")).double())
    with pytest.raises(StoreSchemaError, match=r"\('trajectory', 'reward'\).*float64.*float32"):
        store.add(bad)
    short = pgpe_batch(1).records.exclude(("trajectory", "action"))
    with pytest.raises(StoreSchemaError, match=r"missing \[\('trajectory', 'action'\)\]"):
        store.add(short)
    assert store.iterations == [0]


# ---------------------------------------------------------------------------- torchrl API
def test_extend_takes_records_first_and_equals_add():
    by_add, by_extend = EpisodeStore(window=3), EpisodeStore(window=3)
    for it in range(6):
        r = records(it, n=4, batch=(2,))
        by_add.add(r)
        flat = r.movedim(-1, 0)  # [N, *B]: records first, as torchrl writes them
        index = by_extend.extend(flat)
        assert index.shape == (4,) and "index" not in flat.keys()
    assert_equal(by_add.read(), by_extend.read())
    # one extend may span several iterations, in chronological order; the window applies
    span = EpisodeStore(window=2)
    span.extend(cat([records(0, n=2), records(1, n=3), records(2, n=1)]))
    assert span.iterations == [1, 2] and len(span) == 4
    assert_equal(span.read(), cat([records(1, n=3), records(2, n=1)]))
    with pytest.raises(ValueError, match="chronological order"):
        span.extend(cat([records(4, n=1), records(3, n=1)]))
    with pytest.raises(ValueError, match="older than"):
        span.extend(records(1, n=1))
    assert span.iterations == [1, 2] and len(span) == 4


def test_sample_is_a_minibatch_of_the_window_oldest_first():
    store = EpisodeStore(window=3, generator=torch.Generator().manual_seed(0))
    for it in range(7):
        store.add(records(it, n=5, batch=(2,)))
    window = store.read()
    out = store.sample(6)
    assert out.batch_size == (2, 6)
    its = out["iteration"][0]
    assert bool((its >= 4).all()), "a record outside the window was sampled"
    positions = (its - 4) * 5 + out["return"][0].remainder(1000).long()  # place in the window
    assert positions.unique().numel() == 6, "drawn with replacement"
    assert bool((positions[1:] > positions[:-1]).all()), "not oldest first"
    assert_equal(out.exclude("index"), window[:, positions])
    # the index entry names the storage slots (torchrl's convention)
    assert out["index"].shape == (2, 6)
    with pytest.raises(ValueError, match=r"batch_size must be an int in \[1, 15\]"):
        store.sample(16)
    with pytest.raises(ValueError, match="empty"):
        EpisodeStore().sample(1)


def test_sample_draws_each_record_with_probability_m_over_n():
    # Monte Carlo: inclusion frequency of each of the n = 12 records in R draws of M = 4 is
    # Binomial(R, 1/3); all within 5 standard errors
    store = EpisodeStore(window=3, generator=torch.Generator().manual_seed(1))
    for it in range(5):
        store.add(records(it, n=4))
    draws, m, n = 3000, 4, 12
    counts = torch.zeros(n)
    for _ in range(draws):
        its = store.sample(m)
        place = (its["iteration"] - 2) * 4 + its["return"].remainder(1000).long()
        counts[place] += 1
    p = m / n
    se = (draws * p * (1 - p)) ** 0.5
    assert float((counts - draws * p).abs().max()) < 5 * se, counts


def test_seeded_sampling_is_reproducible_and_survives_save_load(tmp_path):
    def filled(seed):
        store = EpisodeStore(window=2, generator=torch.Generator().manual_seed(seed))
        for it in range(4):
            store.add(records(it, n=6))
        return store

    a, b = filled(3), filled(3)
    assert_equal(a.sample(5), b.sample(5))
    assert not torch.equal(a.sample(5)["return"], filled(4).sample(5)["return"])
    a.save(tmp_path / "a.pt")
    resumed = EpisodeStore(window=2, generator=torch.Generator())
    resumed.load(tmp_path / "a.pt")
    assert_equal(resumed.sample(5), a.sample(5))


def test_getitem_reads_the_window_oldest_first_and_setitem_is_refused():
    store = EpisodeStore(window=2)
    for it in range(5):  # wraps around
        store.add(records(it, n=3))
    assert store[:]["iteration"].tolist() == [3, 3, 3, 4, 4, 4]
    assert int(store[0]["iteration"]) == 3 and int(store[-1]["iteration"]) == 4
    assert store["iteration"].tolist() == [3, 3, 3, 4, 4, 4]
    with pytest.raises(TypeError, match="add"):
        store[0] = records(9, n=1)[0]


def test_read_of_some_keys_is_the_read_of_those_entries_and_copies_no_other(tmp_path):
    """read(keys): the window's entries of ``keys`` only, oldest first, after wrap-around and with
    trial dims, from either storage; nested keys too; a missing key named."""
    for memmap_dir in (None, str(tmp_path)):
        store = EpisodeStore(window=2, memmap_dir=memmap_dir)
        for it in range(5):  # wraps around
            r = records(it, n=3, batch=(2,))
            r["trajectory"] = TensorDict({"obs": r["return"].unsqueeze(-1).expand(2, 3, 7).clone()}, batch_size=[2, 3])
            store.add(r)
        full = store.read()
        some = store.read(["theta", "return", ("trajectory", "obs")])
        assert_equal(some, full.select("theta", "return", ("trajectory", "obs")))
        assert set(store.read(["return", "iteration"]).keys()) == {"return", "iteration"}
        assert some["return"].data_ptr() != full["return"].data_ptr()  # a copy, as read() is
        with pytest.raises(KeyError, match="sample_log_pro'"):
            store.read(["theta", "sample_log_pro"])


def test_a_torchrl_collector_writes_into_the_store():
    from tensordict.nn import TensorDictModuleBase
    from torchrl.collectors import Collector

    from pgpe_rl.envs import ToyEnv

    class ThetaPolicy(TensorDictModuleBase):
        """a = θ s with one θ for every env; writes θ and the iteration into each frame."""

        def __init__(self):
            super().__init__()
            self.theta, self.iteration = torch.tensor([-0.5]), 0
            self.in_keys, self.out_keys = ["observation"], ["action", "theta", "iteration"]

        def forward(self, td):
            obs = td["observation"]
            td["theta"] = self.theta.to(obs.dtype).expand(*obs.shape[:-1], 1).clone()
            td["action"] = obs * td["theta"]
            td["iteration"] = torch.full(obs.shape[:-1], self.iteration, dtype=torch.int64)
            return td

    envs, horizon = 3, 5
    store = EpisodeStore(window=2, theta_dim=1)
    policy = ThetaPolicy()
    collector = Collector(
        ToyEnv(envs, seed=0), policy, frames_per_batch=envs * horizon, total_frames=4 * envs * horizon,
        replay_buffer=store, reset_at_each_iter=True, auto_register_policy_transforms=False,
        postproc=lambda td: td.reshape(-1),  # [E, T] frames -> a flat batch of records
    )
    try:
        for i, out in enumerate(collector):
            assert out is None  # with a replay buffer the collector yields nothing
            assert store.iterations == list(range(max(0, i - 1), i + 1))
            policy.iteration = i + 1
            policy.theta = policy.theta - 0.25
    finally:
        collector.shutdown()
    frames = store.read()
    assert frames.batch_size == (2 * envs * horizon,)
    assert frames["iteration"].tolist() == [2] * 15 + [3] * 15
    assert frames["theta"][:15].eq(-1.0).all() and frames["theta"][15:].eq(-1.25).all()
    torch.testing.assert_close(frames["action"], frames["observation"] * frames["theta"])
    assert store.write_count == 4 * envs * horizon


def test_dumps_loads_round_trip(tmp_path):
    store = EpisodeStore(window=3, generator=torch.Generator().manual_seed(0))
    for it in range(5):
        store.add(pgpe_batch(it).records)
    store.dumps(tmp_path / "dump")
    assert (tmp_path / "dump" / "storage").is_dir() and (tmp_path / "dump" / "episode_store.json").exists()
    back = EpisodeStore(window=3, generator=torch.Generator())
    back.loads(tmp_path / "dump")
    assert_equal(back.read(), store.read())
    assert back.iterations == [2, 3, 4]
    assert_equal(back.sample(4).exclude("index"), store.sample(4).exclude("index"))
    small = EpisodeStore(window=1, keep_trajectories=False)
    small.loads(tmp_path / "dump")
    assert small.iterations == [4] and "trajectory" not in small.read().keys()
    other = EpisodeStore(theta_dim=5)
    with pytest.raises(StoreSchemaError, match=r"\(5,\).*\(12,\)"):
        other.loads(tmp_path / "dump")
    EpisodeStore().dumps(tmp_path / "empty")
    fresh = EpisodeStore()
    fresh.loads(tmp_path / "empty")
    assert len(fresh) == 0 and fresh.schema is None
    with pytest.raises(StoreSchemaError, match="empty store"):
        back.loads(tmp_path / "empty")  # a store with a schema refuses it (as load does)


def test_memmap_storage_holds_the_same_records_on_disk(tmp_path):
    scratch = tmp_path / "scratch"
    on_disk, in_memory = EpisodeStore(window=None, memmap_dir=scratch), EpisodeStore(window=None)
    for it in range(6):  # grows 16 -> 32 -> 64 records
        r = records(it, n=5, batch=(2,))
        on_disk.add(r)
        in_memory.add(r)
    assert_equal(on_disk.read(), in_memory.read())
    assert type(on_disk.storage).__name__ == "LazyMemmapStorage"
    files = [p for p in scratch.rglob("*.memmap")]
    assert files and all(str(p).startswith(str(scratch)) for p in files)
    assert len(list(scratch.iterdir())) == 1, "the storages it outgrew were not removed"
    on_disk.save(tmp_path / "s.pt")
    back = EpisodeStore(window=None)
    back.load(tmp_path / "s.pt")
    assert_equal(back.read(), in_memory.read())
    on_disk.empty()
    assert len(on_disk) == 0 and not list(scratch.rglob("*.memmap"))


def test_a_failed_write_changes_nothing(monkeypatch):
    """A write that fails half-way (after the window evicted, or after the storage grew) leaves
    the store as it was."""
    real_set = LazyTensorStorage.set

    def fail_on_call(k):
        calls = []

        def set_(self, *args, **kwargs):
            calls.append(1)
            if len(calls) == k:
                raise RuntimeError("write failed")
            return real_set(self, *args, **kwargs)

        monkeypatch.setattr(LazyTensorStorage, "set", set_)

    store = EpisodeStore(window=2)
    for it in range(3):  # 8 records in a storage of 8
        store.add(records(it))
    before, storage, state = store.read(), store.storage, store.state_dict()
    cases = [
        (1, records(3)),  # iteration 1 is evicted, then the write fails
        (2, records(3, n=9)),  # the storage grows (first set), then the write fails
    ]
    for k, r in cases:
        fail_on_call(k)
        with pytest.raises(RuntimeError, match="write failed"):
            store.add(r)
        monkeypatch.undo()
        assert store.storage is storage and store.iterations == [1, 2] and len(store) == 8
        assert_equal(store.read(), before)
        assert store.state_dict()["groups"] == state["groups"]
    store.add(records(3))
    assert_equal(store.read(), cat([records(2), records(3)]))
    # the first write of an empty store: no schema is left behind
    fresh = EpisodeStore()
    fail_on_call(1)
    with pytest.raises(RuntimeError, match="write failed"):
        fresh.add(records(0, d=5))
    monkeypatch.undo()
    assert fresh.schema is None and fresh.theta_dim is None and len(fresh) == 0
    fresh.add(records(0, d=3))
    assert fresh.theta_dim == 3


def test_a_version_1_file_is_refused_with_both_versions(tmp_path):
    store = EpisodeStore()
    store.add(records(0))
    payload = store.state_dict()
    payload["version"] = 1
    torch.save(payload, tmp_path / "v1.pt")
    with pytest.raises(StoreCorruptError, match="version 1; this code reads version 2"):
        EpisodeStore().load(tmp_path / "v1.pt")


def _with_trajectory(iteration: int, steps: int | None, batch=(2,), n: int = 3) -> TensorDict:
    """records() plus a nested trajectory of T = 5 steps, with batch [*B, N, T] (``steps``, what
    the episode collectors write) or [*B, N] (None, what collect_linear writes)."""
    td = records(iteration, n=n, batch=batch)
    full = (*batch, n)
    gen = torch.Generator().manual_seed(iteration)
    traj = TensorDict(
        {"observation": torch.randn(*full, 5, 2, generator=gen, dtype=torch.float64),
         "reward": torch.randn(*full, 5, generator=gen, dtype=torch.float64),
         "mask": torch.ones(*full, 5, dtype=torch.bool)},
        batch_size=full if steps is None else (*full, steps),
    )
    td.set("trajectory", traj)
    return td


@pytest.mark.parametrize("steps", [5, None], ids=["trajectory [*B, N, T]", "trajectory [*B, N]"])
@pytest.mark.parametrize("how", ["save", "dumps", "state_dict", "file without the batch dims"])
def test_a_loaded_trajectory_keeps_its_batch_dims(tmp_path, how, steps):
    """Before session 41 a loaded trajectory had batch [*B, n] where the saved one had [*B, n, T]:
    equal leaves, but ``loaded.read() == store.read()`` raised, and the two stores differed. The
    file records each nested entry's batch dims; a file written without them (before) gets the
    dims all its leaves share."""
    store = EpisodeStore(window=2)
    for it in range(3):
        store.add(_with_trajectory(it, steps))
    loaded = EpisodeStore(window=2)
    if how == "save":
        store.save(tmp_path / "s.pt")
        loaded.load(tmp_path / "s.pt")
    elif how == "dumps":
        store.dumps(tmp_path / "d")
        loaded.loads(tmp_path / "d")
    else:
        payload = store.state_dict()
        if how == "file without the batch dims":
            del payload["nested_batch_dims"]
        loaded.load_state_dict(payload)
    a, b = store.read(), loaded.read()
    want = (2, 6, 5) if steps is not None or how == "file without the batch dims" else (2, 6)
    assert b["trajectory"].batch_size == want
    assert_equal(a, b)
    if b["trajectory"].batch_size == a["trajectory"].batch_size:
        assert bool((a == b).all())
    for s in (store, loaded):  # and both take the next iteration's records alike
        s.add(_with_trajectory(3, steps))
    assert_equal(store.read(), loaded.read())


def test_empty_drops_the_theta_dimension_read_from_records_but_not_a_given_one():
    """``empty()`` drops "every record and the schema": before session 41 it kept the d it had
    read from the first records, and records of another d were refused after it."""
    store = EpisodeStore()
    store.add(records(0, d=3))
    store.empty()
    store.add(records(0, d=7))
    assert store.theta_dim == 7 and store.read()["theta"].shape[-1] == 7
    given = EpisodeStore(theta_dim=3)
    given.add(records(0, d=3))
    given.empty()
    with pytest.raises(StoreSchemaError, match=r"\(3,\)"):
        given.add(records(0, d=7))


def test_records_that_require_grad_are_stored_as_data_without_their_graph(tmp_path):
    """A θ drawn by reparameterisation from a parameter requires grad. The store keeps the values
    only: before session 43 its storage took the records' graph, chained one node per add while
    window=1 held 4 records, and read() and load() handed back tensors that required grad."""
    eta = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    store = EpisodeStore(window=1)
    for it in range(3):
        rec = records(it)
        rec["theta"] = rec["theta"] + eta  # a graph back to eta
        store.add(rec)
        store.extend(records(it).movedim(-1, 0).apply(lambda x: x + 0 * eta.sum() if x.is_floating_point() else x))
    window = store.read()
    assert not any(v.requires_grad for v in window.values(True, True))
    assert all(v.grad_fn is None and not v.requires_grad for v in store._storage._storage.values(True, True))
    assert_equal(window, cat([records(2), records(2)]))
    store.save(tmp_path / "s.pt")
    loaded = EpisodeStore(window=1)
    loaded.load(tmp_path / "s.pt")
    assert not any(v.requires_grad for v in loaded.read().values(True, True))


def test_a_damaged_store_file_is_refused_never_read_as_other_records(tmp_path):
    """save() writes a SHA-256 digest of the content and load() checks it. Before, a flipped bit in
    a record's bytes (which torch.load does not notice) loaded as other records without a word (18
    of 60 random flips in an outside probe, session 44). Every single-bit flip of a sample of the
    file's bytes is now either refused (StoreCorruptError or StoreSchemaError, naming the file)
    or leaves the records exactly as saved (bytes torch.load does not read: zip padding); never
    other data."""
    import random

    store = EpisodeStore(window=2)
    store.add(records(0, n=4, batch=(2,)))
    store.add(records(1, n=4, batch=(2,)))
    path = tmp_path / "store.pt"
    store.save(path)
    saved = store.read()
    raw = path.read_bytes()
    rng = random.Random(0)
    outcomes = {"refused": 0, "same": 0}
    for i, pos in enumerate(sorted(rng.sample(range(len(raw)), 150))):
        damaged = bytearray(raw)
        damaged[pos] ^= 1 << (i % 8)
        flipped = tmp_path / "flipped.pt"
        flipped.write_bytes(bytes(damaged))
        target = EpisodeStore(window=2)
        try:
            target.load(flipped)
        except (StoreCorruptError, StoreSchemaError) as err:
            assert str(flipped) in str(err), err
            outcomes["refused"] += 1
            continue
        assert_equal(target.read(), saved)  # read without error: must be the saved records
        outcomes["same"] += 1
    assert outcomes["refused"] > 0, outcomes
    # a flip inside a record's θ bytes is caught by the digest alone: the same file re-saved
    # with torch.save and one θ changed, its checksum left as it was
    payload = torch.load(path, weights_only=True)
    payload["data"]["theta"][0, 0, 0] += 1.0
    torch.save(payload, tmp_path / "edited.pt")
    with pytest.raises(StoreCorruptError, match="does not match its checksum"):
        EpisodeStore(window=2).load(tmp_path / "edited.pt")
    # a file from before the checksum (none in it) still loads
    del payload["checksum"]
    payload["data"]["theta"][0, 0, 0] -= 1.0
    torch.save(payload, tmp_path / "old.pt")
    old = EpisodeStore(window=2)
    old.load(tmp_path / "old.pt")
    assert_equal(old.read(), saved)


@pytest.mark.parametrize("how", ["add", "extend"])
@pytest.mark.parametrize("key, value", [("return", float("nan")), ("theta", float("inf")), ("sampler_tau", -float("inf"))])
def test_a_non_finite_record_is_refused_and_changes_nothing(how, key, value):
    """Before session 44 add took a NaN return, and every loss over the window raised until the
    record left it. The store refuses it, names the entry and index, and keeps what it held."""
    store = EpisodeStore(window=2)
    store.add(records(0, batch=(2,)))
    before = store.read()
    bad = records(1, batch=(2,))
    bad.get(key)[1, 2] = value  # trial 1, episode 2
    where = r"\(1, 2" if how == "add" else r"\(2, 1"  # extend takes records first, [N, *B]
    with pytest.raises(ValueError, match=rf"{how}: the records' '{key}' .* non-finite value .* at index {where}"):
        store.add(bad) if how == "add" else store.extend(bad.movedim(-1, 0))
    assert_equal(store.read(), before)
    assert store.iterations == [0]
