"""Atomic, weights_only checkpoints (RELIABILITY.md: truncated file, other format version)."""

from __future__ import annotations

import os

import pytest
import torch

from pgpe_rl._io import atomic_torch_save
from pgpe_rl.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)


def _state(i):
    return {"config_yaml": "seed: 0\n", "rho": {"eta": torch.full((2, 3), float(i))}, "rng": torch.Generator().manual_seed(i).get_state(), "history": [("eval/expected_return", i, 1.5)]}


def test_round_trip_with_weights_only(tmp_path):
    save_checkpoint(str(tmp_path), _state(3), iteration=3)
    state = torch.load(checkpoint_path(str(tmp_path), 3), weights_only=True)
    assert state["format_version"] == FORMAT_VERSION and state["iteration"] == 3
    assert torch.equal(state["rho"]["eta"], torch.full((2, 3), 3.0))
    g = torch.Generator()
    g.set_state(state["rng"])
    assert torch.equal(torch.rand(3, generator=g), torch.rand(3, generator=torch.Generator().manual_seed(3)))


def test_keeps_the_newest_two_and_resumes_from_the_newest(tmp_path):
    for i in range(1, 5):
        save_checkpoint(str(tmp_path), _state(i), iteration=i)
    assert sorted(os.listdir(tmp_path / "checkpoints")) == ["ckpt_00000003.pt", "ckpt_00000004.pt"]
    assert latest_checkpoint(str(tmp_path))["iteration"] == 4


def test_truncated_checkpoint_is_a_clear_error_and_resume_falls_back(tmp_path):
    save_checkpoint(str(tmp_path), _state(1), iteration=1)
    save_checkpoint(str(tmp_path), _state(2), iteration=2)
    newest = checkpoint_path(str(tmp_path), 2)
    with open(newest, "rb") as f:
        data = f.read()
    with open(newest, "wb") as f:
        f.write(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt or truncated checkpoint .*ckpt_00000002.pt"):
        load_checkpoint(newest)
    with pytest.warns(RuntimeWarning, match="skipping unusable checkpoint"):
        assert latest_checkpoint(str(tmp_path))["iteration"] == 1


def test_other_format_version_is_refused_naming_both(tmp_path):
    path = str(tmp_path / "x.pt")
    torch.save({"format_version": FORMAT_VERSION + 1, "iteration": 0}, path)
    with pytest.raises(CheckpointError, match=f"format version {FORMAT_VERSION + 1}; this pgpe_rl reads version {FORMAT_VERSION}"):
        load_checkpoint(path)


def test_atomic_save_leaves_the_old_file_when_writing_fails(tmp_path):
    path = str(tmp_path / "a.pt")
    atomic_torch_save({"v": torch.tensor(1)}, path)

    class Boom:
        def __reduce__(self):
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        atomic_torch_save({"v": Boom()}, path)
    assert torch.load(path, weights_only=True)["v"].item() == 1
    assert [n for n in os.listdir(tmp_path) if n.endswith(".tmp")] == []


def test_no_checkpoint_is_none(tmp_path):
    assert latest_checkpoint(str(tmp_path)) is None


def _flip_a_byte_of(path, tensor):
    """Flip one bit of the first byte of ``tensor``'s data where it lies in the file."""
    raw = tensor.contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()
    with open(path, "rb") as f:
        data = bytearray(f.read())
    at = data.find(raw)
    assert at >= 0 and data.find(raw, at + 1) < 0, "the tensor's bytes are not in the file exactly once"
    data[at] ^= 0x01
    with open(path, "wb") as f:
        f.write(bytes(data))


def test_a_flipped_byte_in_a_tensor_is_caught_naming_the_file_and_resume_falls_back(tmp_path):
    # torch.load reads such a file without complaint (the zip's CRCs are not checked): only the
    # content digest notices
    save_checkpoint(str(tmp_path), _state(1), iteration=1)
    state = _state(2)
    state["rho"]["eta"] = torch.arange(6, dtype=torch.float64).reshape(2, 3) * 0.7312 + 11.0
    save_checkpoint(str(tmp_path), state, iteration=2)
    newest = checkpoint_path(str(tmp_path), 2)
    _flip_a_byte_of(newest, state["rho"]["eta"])
    flipped = torch.load(newest, weights_only=True)["rho"]["eta"]
    assert not torch.equal(flipped, state["rho"]["eta"])  # the file still loads, with η changed
    with pytest.raises(CheckpointError, match=r"corrupt checkpoint .*ckpt_00000002.pt: its content does not match its checksum"):
        load_checkpoint(newest)
    with pytest.warns(RuntimeWarning, match="skipping unusable checkpoint.*ckpt_00000002.pt"):
        assert latest_checkpoint(str(tmp_path))["iteration"] == 1


def test_the_digest_covers_keys_types_shapes_and_values():
    from pgpe_rl.checkpoint import content_digest

    base = {"a": torch.zeros(2, 3), "b": [1, "x"], "c": 1.5}
    d = content_digest(base)
    assert content_digest({**base, "checksum": "anything"}) == d  # the digest itself is left out
    assert content_digest({"c": 1.5, "b": [1, "x"], "a": torch.zeros(2, 3)}) == d  # key order
    for other in ({**base, "a": torch.zeros(3, 2)}, {**base, "a": torch.zeros(2, 3, dtype=torch.float64)},
                  {**base, "a": torch.zeros(2, 3).index_fill(1, torch.tensor([2]), 1e-30)}, {**base, "b": [1, "y"]},
                  {**base, "b": (1, "x", None)}, {**base, "c": 1}, {**base, "d": 0}):
        assert content_digest(other) != d


def test_a_checkpoint_without_its_checksum_is_refused(tmp_path):
    path = str(tmp_path / "x.pt")
    torch.save({"format_version": FORMAT_VERSION, "iteration": 0}, path)
    with pytest.raises(CheckpointError, match="x.pt: it has no checksum"):
        load_checkpoint(path)


def test_a_version_1_checkpoint_without_a_digest_still_loads(tmp_path):
    path = str(tmp_path / "v1.pt")
    torch.save({"format_version": 1, "iteration": 4, "config_yaml": "seed: 0\n"}, path)
    assert load_checkpoint(path)["iteration"] == 4


def test_expanded_and_empty_tensors_are_digested(tmp_path):
    # a [1] view of an expanded scalar has stride 0 and counts as contiguous (the records'
    # iteration column of a one-trial run is one)
    state = {"x": torch.tensor([1.0], dtype=torch.float64).expand(4)[:1], "y": torch.ones(2, 1).expand(2, 3), "z": torch.zeros(0, 4)}
    save_checkpoint(str(tmp_path), state, iteration=0)
    loaded = load_checkpoint(checkpoint_path(str(tmp_path), 0))
    assert torch.equal(loaded["y"], torch.ones(2, 3))
