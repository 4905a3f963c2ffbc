"""The reuse window as torchrl parts: IterationWindowWriter and WindowSampler in a plain buffer."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from pgpe_rl.data import IterationWindowWriter, WindowSampler


def rows(iteration: int, n: int) -> TensorDict:
    return TensorDict(
        {"x": iteration * 100 + torch.arange(n), "iteration": torch.full((n,), iteration)},
        batch_size=(n,),
    )


def buffer(window: int | None, capacity: int, seed: int = 0):
    writer = IterationWindowWriter(window)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity), writer=writer, sampler=WindowSampler(writer),
        generator=torch.Generator().manual_seed(seed),
    )
    return rb, writer


def window_x(rb, writer) -> list[int]:
    return rb.storage.get(writer.window_index())["x"].tolist()


def test_keeps_the_last_k_iterations_by_value_with_varying_sizes():
    rb, writer = buffer(window=2, capacity=10)
    sizes = {0: 3, 1: 1, 2: 4, 4: 2, 5: 5}  # iteration 3 skipped
    for it, n in sizes.items():
        rb.extend(rows(it, n))
        kept = [i for i in sizes if it - 2 < i <= it]
        assert writer.iterations == kept
        assert window_x(rb, writer) == [i * 100 + j for i in kept for j in range(sizes[i])]
    # torchrl's round-robin writer over K·N slots keeps the last K·N records, not K iterations
    plain = TensorDictReplayBuffer(storage=LazyTensorStorage(2 * 3))
    for it, n in sizes.items():
        plain.extend(rows(it, n))
    assert sorted(plain[:]["iteration"].tolist()) != [4, 4, 5, 5, 5, 5, 5]


def test_a_window_that_does_not_fit_is_refused_before_writing():
    rb, writer = buffer(window=None, capacity=5)
    rb.extend(rows(0, 3))
    with pytest.raises(RuntimeError, match="needs 6 records but the storage holds 5"):
        rb.extend(rows(1, 3))
    assert writer.iterations == [0] and window_x(rb, writer) == [0, 1, 2]


def test_the_writer_refuses_records_out_of_order_or_without_iteration():
    rb, writer = buffer(window=3, capacity=10)
    rb.extend(rows(2, 2))
    with pytest.raises(ValueError, match="older than the newest stored iteration 2"):
        rb.extend(rows(1, 1))
    with pytest.raises(ValueError, match="lack the 'iteration'"):
        rb.extend(rows(3, 1).exclude("iteration"))
    with pytest.raises(ValueError, match="window must be a positive int"):
        IterationWindowWriter(0)


def test_the_sampler_draws_distinct_window_records_oldest_first_reproducibly():
    rb, writer = buffer(window=2, capacity=8, seed=5)
    for it in range(5):  # wraps around the 8 slots
        rb.extend(rows(it, 4))
    batch = rb.sample(5)
    x = batch["x"].tolist()
    assert len(set(x)) == 5 and x == sorted(x) and all(v >= 300 for v in x)
    assert torch.equal(rb.storage.get(batch["index"])["x"], batch["x"])  # index = storage slots
    again, _ = buffer(window=2, capacity=8, seed=5)
    for it in range(5):
        again.extend(rows(it, 4))
    assert again.sample(5)["x"].tolist() == x


def test_writer_state_round_trips():
    rb, writer = buffer(window=2, capacity=6)
    for it in range(4):
        rb.extend(rows(it, 2))
    state = writer.state_dict()
    other = IterationWindowWriter(2)
    other.load_state_dict(state)
    assert other.state_dict() == state and other.iterations == [2, 3]


def test_the_buffer_adds_one_record_and_dumps_and_loads_the_window(tmp_path):
    """TorchRL's own calls on the writer: ``rb.add`` (one record, no record dimension) joins its
    iteration's group; ``rb.dumps``/``rb.loads`` bring back the window and the data."""
    rb, writer = buffer(window=2, capacity=8)
    rb.extend(rows(0, 2))
    slot = rb.add(rows(1, 1)[0])
    assert slot == 2 and writer.iterations == [0, 1] and window_x(rb, writer) == [0, 1, 100]
    rb.add(rows(1, 1)[0])
    assert window_x(rb, writer) == [0, 1, 100, 100]
    rb.dumps(tmp_path / "rb")
    again, other = buffer(window=2, capacity=8)
    again.loads(tmp_path / "rb")
    assert other.state_dict() == writer.state_dict() and window_x(again, other) == [0, 1, 100, 100]
