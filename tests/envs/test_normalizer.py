"""The running observation normaliser against the mean and variance of all states it was given,
its frozen map between refreshes, and its state_dict round trip."""

from __future__ import annotations

import io

import pytest
import torch

from pgpe_rl.envs import ObservationNormalizer


def _batches(gen):
    """Three batches of masked states [E, T, o], with very different means and scales."""
    out = []
    for e, t, shift, scale in [(3, 7, 5.0, 0.1), (4, 2, -2.0, 3.0), (2, 11, 100.0, 1e-3)]:
        obs = shift + scale * torch.randn(e, t, 3, generator=gen, dtype=torch.float64)
        mask = torch.rand(e, t, generator=gen) < 0.7
        mask[:, 0] = True
        out.append((obs, mask))
    return out


def test_running_statistics_are_those_of_every_masked_state(gen):
    norm = ObservationNormalizer(3)
    batches = _batches(gen)
    for obs, mask in batches:
        norm.update(obs, mask)
    states = torch.cat([obs[mask] for obs, mask in batches])
    assert norm.count.item() == states.shape[0]
    torch.testing.assert_close(norm.mean, states.mean(0), rtol=1e-13, atol=0)
    torch.testing.assert_close(norm.var, states.var(0, unbiased=False), rtol=1e-11, atol=0)


def test_map_is_identity_until_refresh_then_frozen(gen):
    norm = ObservationNormalizer(3)
    s = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    assert torch.equal(norm(s), s)
    (obs, mask), (obs2, mask2), _ = _batches(gen)
    norm.update(obs, mask)
    assert torch.equal(norm(s), s)  # update alone does not move the applied map
    moved = norm.refresh()
    assert moved > 0
    states = obs[mask]
    want = (s - states.mean(0)) / states.var(0, unbiased=False).sqrt()
    torch.testing.assert_close(norm(s), want, rtol=1e-12, atol=1e-12)
    before = norm(s)
    norm.update(obs2, mask2)
    assert torch.equal(norm(s), before)  # frozen until the next refresh
    assert norm.refresh() > 0 and not torch.equal(norm(s), before)
    assert norm.refresh() == 0.0  # nothing new


def test_a_constant_coordinate_is_only_centred():
    norm = ObservationNormalizer(2)
    obs = torch.tensor([[1.0, 3.0], [2.0, 3.0], [3.0, 3.0]], dtype=torch.float64)
    norm.update(obs)
    norm.refresh()
    assert norm.scale[1].item() == 1.0 and norm.loc[1].item() == 3.0
    out = norm(torch.tensor([[2.0, 4.0]], dtype=torch.float64))
    assert out[0, 1].item() == 1.0 and torch.isfinite(out).all()


def test_clip_and_dtype():
    norm = ObservationNormalizer(1, clip=2.0)
    norm.update(torch.tensor([[0.0], [2.0]], dtype=torch.float64))
    norm.refresh()
    out = norm(torch.tensor([[100.0], [1.5]], dtype=torch.float32))
    assert out.dtype == torch.float32 and out.tolist() == [[2.0], [0.5]]


def test_state_dict_round_trip(gen):
    norm = ObservationNormalizer(3)
    for obs, mask in _batches(gen):
        norm.update(obs, mask)
    norm.refresh()
    norm.update(*_batches(gen)[0])  # running stats now differ from the applied ones
    state = norm.state_dict()
    assert set(state) == {"count", "mean", "m2", "loc", "scale"}
    other = ObservationNormalizer(3)
    other.load_state_dict(state)
    s = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    assert torch.equal(other(s), norm(s))
    for key in state:
        assert torch.equal(getattr(other, key), getattr(norm, key))
    other.refresh(), norm.refresh()
    assert torch.equal(other(s), norm(s))
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    saved = torch.load(buf, weights_only=True)  # a checkpoint reads it without pickled objects
    assert all(torch.equal(saved[k], state[k]) for k in state)


def test_bad_input_is_refused_before_any_change():
    norm = ObservationNormalizer(2)
    with pytest.raises(ValueError, match="obs_dim must be a positive int"):
        ObservationNormalizer(0)
    with pytest.raises(ValueError, match="clip must be > 0"):
        ObservationNormalizer(2, clip=0.0)
    with pytest.raises(ValueError, match="observations must end in 2"):
        norm.update(torch.zeros(3, 4))
    with pytest.raises(ValueError, match=r"mask must be bool of shape \(3,\)"):
        norm.update(torch.zeros(3, 2), torch.ones(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="NaN or inf"):
        norm.update(torch.tensor([[0.0, float("nan")]]))
    assert norm.count.item() == 0 and torch.equal(norm.m2, torch.zeros(2, dtype=torch.float64))
