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
    torch.testing.assert_close(norm.mean[0], states.mean(0), rtol=1e-13, atol=0)
    torch.testing.assert_close(norm.var[0], states.var(0, unbiased=False), rtol=1e-11, atol=0)


def test_map_is_identity_until_refresh_then_frozen(gen):
    norm = ObservationNormalizer(3)
    s = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    assert torch.equal(norm(s), s)
    (obs, mask), (obs2, mask2), _ = _batches(gen)
    norm.update(obs, mask)
    assert torch.equal(norm(s), s)  # update alone does not move the applied map
    moved = norm.refresh()
    states = obs[mask]
    std = states.var(0, unbiased=False).sqrt()
    # how far the map moved from the identity (loc 0, scale 1): the largest over coordinates of
    # |Δloc|/scale + |log(scale′/scale)|, what env.normalizer_clear_shift is compared with
    per_coordinate = states.mean(0).abs() + std.log().abs()
    assert moved.shape == (1,) and per_coordinate.amax() > per_coordinate.mean() * 1.01
    torch.testing.assert_close(moved[0], per_coordinate.amax(), rtol=1e-12, atol=0)
    want = (s - states.mean(0)) / std
    torch.testing.assert_close(norm(s), want, rtol=1e-12, atol=1e-12)
    before = norm(s)
    norm.update(obs2, mask2)
    assert torch.equal(norm(s), before)  # frozen until the next refresh
    assert norm.refresh().item() > 0 and not torch.equal(norm(s), before)
    assert norm.refresh().item() == 0.0  # nothing new


def test_a_constant_coordinate_is_only_centred():
    norm = ObservationNormalizer(2)
    obs = torch.tensor([[1.0, 3.0], [2.0, 3.0], [3.0, 3.0]], dtype=torch.float64)
    norm.update(obs)
    norm.refresh()
    assert norm.scale[0, 1].item() == 1.0 and norm.loc[0, 1].item() == 3.0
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
    with pytest.raises(ValueError, match="trials must be a positive int"):
        ObservationNormalizer(2, trials=0)
    with pytest.raises(ValueError, match="clip must be > 0"):
        ObservationNormalizer(2, clip=0.0)
    with pytest.raises(ValueError, match="observations must end in 2"):
        norm.update(torch.zeros(3, 4))
    with pytest.raises(ValueError, match=r"mask must be bool of shape \(3,\)"):
        norm.update(torch.zeros(3, 2), torch.ones(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="NaN or inf"):
        norm.update(torch.tensor([[0.0, float("nan")]]))
    assert norm.count.item() == 0 and torch.equal(norm.m2, torch.zeros(1, 2, dtype=torch.float64))


def test_trials_keep_their_own_statistics(gen):
    """Three trials, states [B, E, T, o]: each trial's statistics are those of its own states
    only (a trial without states keeps the identity); rows pick their trial's map."""
    norm = ObservationNormalizer(3, trials=3)
    obs = torch.randn(3, 4, 6, 3, generator=gen, dtype=torch.float64) * torch.tensor([1.0, 10.0, 0.1]).view(3, 1, 1, 1)
    obs = obs + torch.tensor([0.0, -5.0, 7.0], dtype=torch.float64).view(3, 1, 1, 1)
    mask = torch.rand(3, 4, 6, generator=gen) < 0.6
    mask[2] = False  # trial 2 saw nothing
    norm.update(obs, mask)
    norm.update(obs[:, :1] * 2.0, None)  # a second batch, unmasked
    for b in range(2):
        states = torch.cat([obs[b][mask[b]], (obs[b, :1] * 2.0).reshape(-1, 3)])
        torch.testing.assert_close(norm.mean[b], states.mean(0), rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(norm.var[b], states.var(0, unbiased=False), rtol=1e-11, atol=1e-14)
    states2 = (obs[2, :1] * 2.0).reshape(-1, 3)
    torch.testing.assert_close(norm.mean[2], states2.mean(0), rtol=1e-12, atol=1e-14)
    moved = norm.refresh()
    assert moved.shape == (3,) and bool((moved > 0).all())
    s = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    trial = torch.tensor([0, 1, 2, 1, 0])
    want = (s - norm.loc[trial]) / norm.scale[trial]
    assert torch.equal(norm(s, trial), want)
    with pytest.raises(ValueError, match="needs the trial of each observation"):
        norm(s)
    with pytest.raises(ValueError, match=r"observations must be \[B, ..., o\] with B = 3"):
        norm.update(torch.zeros(2, 5, 3))
    fresh = ObservationNormalizer(2, trials=2)
    fresh.update(torch.ones(2, 3, 2), torch.tensor([[True, True, True], [False, False, False]]))
    fresh.refresh()
    assert fresh.loc[1].tolist() == [0.0, 0.0] and fresh.scale[1].tolist() == [1.0, 1.0]  # no states: identity


def _stats(gen, *shape):
    loc = torch.randn(*shape, generator=gen, dtype=torch.float64)
    scale = torch.rand(*shape, generator=gen, dtype=torch.float64) * 2.0 + 0.1
    return loc, scale


def test_remapped_theta_acts_the_same_under_the_new_map(gen):
    from pgpe_rl.envs import IdentityBiasFeatures, remap_linear_theta
    from pgpe_rl.policies import LinearPolicy

    o, k, n = 3, 2, 5
    old_loc, old_scale = _stats(gen, n, o)
    new_loc, new_scale = _stats(gen, n, o)
    theta = torch.randn(n, (o + 1) * k, generator=gen, dtype=torch.float64)
    theta_new, log_det = remap_linear_theta(theta, old_loc, old_scale, new_loc, new_scale, k)
    s = torch.randn(n, o, generator=gen, dtype=torch.float64) * 3.0
    old = LinearPolicy(IdentityBiasFeatures(o), theta, action_dim=k).act((s - old_loc) / old_scale)["action"]
    new = LinearPolicy(IdentityBiasFeatures(o), theta_new, action_dim=k).act((s - new_loc) / new_scale)["action"]
    torch.testing.assert_close(new, old, rtol=1e-12, atol=1e-12)
    # log|det| against the Jacobian of the map itself
    for e in range(n):
        jac = torch.autograd.functional.jacobian(
            lambda t: remap_linear_theta(t, old_loc[e], old_scale[e], new_loc[e], new_scale[e], k)[0], theta[e]
        )
        torch.testing.assert_close(log_det[e], torch.linalg.slogdet(jac)[1], rtol=1e-12, atol=1e-12)
    # without the bias row only σ may change
    w_new, _ = remap_linear_theta(theta[:, : o * k], old_loc, old_scale, old_loc, new_scale, k, bias=False)
    torch.testing.assert_close(w_new, (theta[:, : o * k].unflatten(-1, (o, k)) * (new_scale / old_scale).unsqueeze(-1)).flatten(-2))
    with pytest.raises(ValueError, match="without a bias feature"):
        remap_linear_theta(theta[:, : o * k], old_loc, old_scale, new_loc, new_scale, k, bias=False)


def test_remapped_records_carry_the_density_of_the_image_sampler(gen):
    """log q(θ′) of a remapped record is the log-density of θ′ under the image of p(·|ρ′), a
    Gaussian N(Aη′, A diag(τ′²) Aᵀ) (computed here with A from autograd); its sampler_eta is Aη′
    and its sampler_tau the image's marginal standard deviations."""
    from tensordict import TensorDict

    from pgpe_rl.envs import remap_linear_theta, remap_records
    from pgpe_rl.estimators import hyper_log_prob

    trials, n, o, k = 2, 3, 2, 1
    d = (o + 1) * k
    eta = torch.randn(trials, d, generator=gen, dtype=torch.float64)
    tau = torch.rand(trials, d, generator=gen, dtype=torch.float64) + 0.2
    theta = eta.unsqueeze(-2) + tau.unsqueeze(-2) * torch.randn(trials, n, d, generator=gen, dtype=torch.float64)
    old_loc, old_scale = _stats(gen, trials, n, o)
    records = TensorDict(
        {"theta": theta, "sample_log_prob": hyper_log_prob(theta, eta, tau), "sampler_eta": eta.unsqueeze(-2).expand(trials, n, d),
         "sampler_tau": tau.unsqueeze(-2).expand(trials, n, d), "obs_loc": old_loc, "obs_scale": old_scale,
         "return": torch.randn(trials, n, generator=gen, dtype=torch.float64)},
        batch_size=(trials, n),
    )
    norm = ObservationNormalizer(o, trials=trials)
    norm.loc.copy_(torch.randn(trials, o, generator=gen, dtype=torch.float64))
    norm.scale.copy_(torch.rand(trials, o, generator=gen, dtype=torch.float64) + 0.5)
    out = remap_records(records, norm, action_dim=k)
    assert torch.equal(out["return"], records["return"]) and torch.equal(out["obs_loc"][:, 0], norm.loc)
    for b in range(trials):
        for i in range(n):
            def f(t, b=b, i=i):
                return remap_linear_theta(t, old_loc[b, i], old_scale[b, i], norm.loc[b], norm.scale[b], k)[0]

            a = torch.autograd.functional.jacobian(f, theta[b, i])
            image = torch.distributions.MultivariateNormal(a @ eta[b], a @ torch.diag(tau[b].square()) @ a.T)
            torch.testing.assert_close(out["sample_log_prob"][b, i], image.log_prob(out["theta"][b, i]), rtol=1e-10, atol=1e-10)
            torch.testing.assert_close(out["sampler_eta"][b, i], a @ eta[b], rtol=1e-12, atol=1e-12)
            torch.testing.assert_close(out["sampler_tau"][b, i], image.covariance_matrix.diagonal().sqrt(), rtol=1e-12, atol=1e-12)
    # a record already in the current map is unchanged
    same = records.clone()
    same["obs_loc"] = norm.loc.unsqueeze(1).expand(trials, n, o).clone()
    same["obs_scale"] = norm.scale.unsqueeze(1).expand(trials, n, o).clone()
    again = remap_records(same, norm, action_dim=k)
    torch.testing.assert_close(again["theta"], same["theta"], rtol=1e-15, atol=1e-15)
    assert torch.equal(again["sample_log_prob"], same["sample_log_prob"])
    with pytest.raises(ValueError, match="clip is not affine"):
        remap_records(records, ObservationNormalizer(o, trials=trials, clip=5.0), action_dim=k)


def test_one_state_sets_the_centre_and_keeps_unit_scale():
    """The smallest inputs: one state per trial, [B, o] with B = 2 (no episode or step dims).
    A trial that saw one state is centred on it with scale 1 (its variance is 0); a trial that saw
    none keeps the identity and did not move."""
    norm = ObservationNormalizer(2, trials=2)
    x = torch.tensor([[3.0, -4.0], [7.0, 9.0]], dtype=torch.float64)
    norm.update(x, torch.tensor([True, False]))
    assert norm.count.tolist() == [1.0, 0.0]
    moved = norm.refresh()
    assert norm.loc.tolist() == [[3.0, -4.0], [0.0, 0.0]] and norm.scale.tolist() == [[1.0, 1.0], [1.0, 1.0]]
    assert moved.tolist() == [4.0, 0.0]  # max |Δloc| / 1
