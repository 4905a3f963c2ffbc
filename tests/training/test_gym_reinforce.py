"""The REINFORCE family on a task whose episodes end early (``env=gym``): the Gaussian policy
a ~ N(Mᵀφ(s), σ²) through TorchRL's collector, records of the steps taken (their statistics, their
behaviour log-likelihood, their length), read by every method of the family (REINFORCE, -OB,
IW-REINFORCE-OB, eNAC, TIW-eNAC, RWR, R³), the evaluation of the Gaussian policy and of its mean
action, and a resumed run's bits.

Before session 37 ``pgpe-train env=gym algo=reinforce_ob`` was refused ("wired for the PGPE family
only"); before session 38 eNAC, TIW-eNAC, RWR and R³ were ("need every episode's T steps")."""

from __future__ import annotations

import os

import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("gymnasium", reason="the gym extra (part of the test extra) is not installed")

from pgpe_rl.checkpoint import latest_checkpoint  # noqa: E402
from pgpe_rl.distributions import LinearGaussianPolicyParams  # noqa: E402
from pgpe_rl.envs.features import IdentityBiasFeatures  # noqa: E402
from pgpe_rl.estimators import policy_log_prob, statistics_enac_gradient, statistics_rwr_update  # noqa: E402
from pgpe_rl.estimators.reinforce import statistics_terms, trajectory_statistics  # noqa: E402
from pgpe_rl.objectives import EpisodicNACLoss, GaussianReinforceLoss, RewardWeightedRegression  # noqa: E402
from pgpe_rl.policies import LinearPolicy  # noqa: E402
from pgpe_rl.policies.episode import EpisodePolicy  # noqa: E402
from pgpe_rl.train import train  # noqa: E402

from ._util import compose_cfg  # noqa: E402

D64 = torch.float64
PENDULUM = ("env=gym", "env.id=InvertedPendulum-v5", "env.horizon=200", "trials=2", "episodes=6", "eval_episodes=2",
            "logger.progress=false", "logger.plot=false", "logger.tensorboard=false")


def test_the_gaussian_episode_policy_samples_around_the_mean_action_and_applies_its_clip():
    """Step t of episode e: a = Θₑᵀφ(s) + σₑ ⊙ ε[e, t], ε the generator's [E, T, k] draw of the
    collection (row e, step t, also where only some rows step, at other steps each), written
    unclipped as action_sample beside φ; the env's action is its clip; σₑ = 0 is the mean action,
    as is a table never drawn; a step past T reads step T − 1."""
    phi = IdentityBiasFeatures(2)
    pol = EpisodePolicy(LinearPolicy(phi, action_dim=2, features_key="features"), 3, action_low=torch.full((2,), -1.0, dtype=D64),
                        action_high=torch.full((2,), 1.0, dtype=D64), gaussian=True)
    theta = torch.randn(3, 6, generator=torch.Generator().manual_seed(1), dtype=D64)
    pol.set_theta(theta)
    obs = torch.randn(3, 2, generator=torch.Generator().manual_seed(2), dtype=D64)
    mean = (torch.cat([obs, torch.ones(3, 1, dtype=D64)], -1).unsqueeze(-2) @ theta.reshape(3, 3, 2)).squeeze(-2)
    with pytest.raises(ValueError, match="needs the noise table"):
        pol.set_noise(torch.ones(3, 2, dtype=D64), torch.Generator())
    pol.allocate_noise(4)
    out = pol.act(obs)
    assert torch.equal(out["action_sample"], mean) and torch.equal(out["features"][:, -1], torch.ones(3, dtype=D64))
    sigma = torch.tensor([[0.5, 2.0], [0.0, 0.0], [1.0, 3.0]], dtype=D64)
    pol.set_noise(sigma, torch.Generator().manual_seed(9))
    eps = torch.randn(3, 4, 2, generator=torch.Generator().manual_seed(9), dtype=D64)
    step = torch.tensor([0, 2, 3])
    out = pol.act(obs, step=step)
    want = mean + sigma * eps[torch.arange(3), step]
    torch.testing.assert_close(out["action_sample"], want, rtol=0, atol=1e-15)
    assert torch.equal(out["action_sample"][1], mean[1])  # σ = 0: the mean action
    assert torch.equal(out["action"], out["action_sample"].clamp(-1.0, 1.0))
    # rows 2 and 0 only (a worker's or a partial batch), at steps 1 and 7 (past T = 4: step 3)
    part = pol.act(obs[[2, 0]], torch.tensor([2, 0]), torch.tensor([1, 7]))
    torch.testing.assert_close(part["action_sample"], mean[[2, 0]] + sigma[[2, 0]] * eps[[2, 0], [1, 3]], rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match=r"sigma must have shape \[E, k\] = \[3, 2\]"):
        pol.set_noise(sigma[:2], torch.Generator())
    with pytest.raises(ValueError, match="finite and >= 0"):
        pol.set_noise(-sigma, torch.Generator())
    pol.set_noise(None)
    assert torch.equal(pol.act(obs, step=step)["action_sample"], mean)
    plain = EpisodePolicy.linear(phi, 2, 3)
    with pytest.raises(ValueError, match="gaussian=True"):
        plain.set_noise(sigma, torch.Generator())
    class NoActionDim(torch.nn.Module):
        param_dim = 6

        def set_theta(self, theta): ...

        def act(self, obs): ...

    with pytest.raises(TypeError, match="needs a θ-policy with action_dim"):
        EpisodePolicy(NoActionDim(), 3, gaussian=True)


def test_the_records_of_episodes_that_end_early_are_the_statistics_of_the_steps_taken():
    """The collector on InvertedPendulum (every episode falls before T = 200) under (M, σ): the
    batch's φ and sampled a are zero after each episode's length L (φ's bias column is 1 exactly
    on the steps taken); each record holds their statistics (the sums over those steps), not the
    steps; its behaviour log-likelihood is Σ_{t<L} log π(aₜ|φₜ; M, σ) (policy_log_prob over the
    steps taken); and the loss at the (M, σ) that drew the records gives each the log-weight 0,
    so their ESS is their count."""
    from pgpe_rl.collectors import EpisodeCollector, episode_policy
    from pgpe_rl.envs import make_gym_env

    env = make_gym_env("InvertedPendulum-v5", 6, dtype=D64, seed=0)
    pol = episode_policy(env, IdentityBiasFeatures(4), 6, gaussian=True, trials=2, normalize_obs=True)
    collector = EpisodeCollector(env, pol, horizon=200)
    gen = torch.Generator().manual_seed(4)
    mu = 0.3 * torch.randn(2, 5, 1, generator=gen, dtype=D64)
    sigma = torch.tensor([[0.4], [0.9]], dtype=D64)
    pol.set_noise(sigma.repeat_interleave(3, 0), gen)
    collector.set_seed(3)
    batch = collector.collect(mu.flatten(-2).unsqueeze(-2).expand(2, 3, 5), gamma=1.0, gaussian=(mu, sigma))
    collector.shutdown()
    # the records' (M, σ) are copies, not views: stepping the parameters in place leaves them
    mu_step, sigma_step = mu.clone(), sigma.clone()
    mu.add_(1.0), sigma.mul_(2.0)
    assert torch.equal(batch.records["sampler_mu"], mu_step.unsqueeze(1).expand(2, 3, 5, 1))
    assert torch.equal(batch.records["sampler_sigma"], sigma_step.unsqueeze(1).expand(2, 3, 1))
    mu.copy_(mu_step), sigma.copy_(sigma_step)
    rec, traj = batch.records, batch.trajectories
    assert "features" not in rec.keys() and "action" not in rec.keys()
    length, f, a = rec["length"], traj["features"], traj["action_sample"]
    assert f.shape == (2, 3, 200, 5) and int(length.max()) < 200 and int(length.min()) >= 1
    taken = torch.arange(200) < length.unsqueeze(-1)
    assert torch.equal(f[..., -1], taken.to(D64))  # the bias feature: 1 on the steps taken, 0 after
    assert not bool(a[~taken].any()) and bool(a[taken].abs().gt(0).all())
    # the noise of step t of episode e is row (e, t) of the table drawn for this collection
    resid = a - f @ mu.repeat_interleave(3, 0).reshape(2, 3, 5, 1)
    torch.testing.assert_close(resid[taken], pol.noise.reshape(2, 3, 200, 1)[taken], rtol=0, atol=1e-12)
    # the env got the clip of the sample (InvertedPendulum's action bound is 3)
    assert torch.equal(traj["action"][taken], a[taken].clamp(-3.0, 3.0).to(traj["action"].dtype))
    stats = trajectory_statistics(a, f)
    for key, want in (("features_gram", stats.gram), ("features_action", stats.features_action), ("action_sq", stats.action_sq)):
        torch.testing.assert_close(rec[key], want, rtol=1e-12, atol=1e-12)
    log_q = (policy_log_prob(a, f, mu, sigma) * taken).sum(-1)
    torch.testing.assert_close(rec["sample_log_prob"], log_q, rtol=1e-10, atol=1e-9)
    loss = GaussianReinforceLoss(LinearGaussianPolicyParams(mu.clone(), sigma.clone()), weighting="importance")
    out = loss(rec)
    assert float(out["max_log_weight"].abs().max()) == 0.0
    torch.testing.assert_close(out["ess"], torch.full((2,), 3.0, dtype=D64), rtol=1e-12, atol=0)
    _the_natural_and_em_updates_read_the_steps_taken(rec, a, f, length, mu, sigma)


def _the_natural_and_em_updates_read_the_steps_taken(rec, a, f, length, mu, sigma):
    """TIW-eNAC's loss and R³'s update on these records, at a policy other than the one that drew
    them: −∇loss is statistics_enac_gradient's g, and the update statistics_rwr_update's, both over
    the batch's steps taken and each record's length (a loss that took T = 200 for every record
    would differ), with the weights Σ_{t<L} log π − log π′ truncated at 2."""
    mu2, sigma2 = mu + 0.02, 0.8 * sigma
    stats = trajectory_statistics(a, f)
    log_w = statistics_terms(stats, length, mu2, sigma2, rec["sample_log_prob"]).log_weights
    assert bool((log_w > 0.7).any()) and bool((log_w < 0.69).any())  # some truncated at log 2, some not
    params = LinearGaussianPolicyParams(mu2.clone().requires_grad_(True), sigma2.clone().requires_grad_(True))
    out = EpisodicNACLoss(params, weighting="importance", truncation=2.0)(rec)
    out["loss_enac"].backward()
    want, want_j, want_lw, _ = statistics_enac_gradient(stats, length, mu2, sigma2, rec["return"], rec["sample_log_prob"], 2.0)
    torch.testing.assert_close(-params.mu.grad, want.mu, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(-params.sigma.grad, want.sigma, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out["baseline"], want_j, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(out["max_log_weight"], want_lw.amax(-1), rtol=0, atol=1e-12)
    params = LinearGaussianPolicyParams(mu2.clone(), sigma2.clone())
    RewardWeightedRegression(params, weighting="importance", truncation=2.0).step(rec)
    u = rec["return"] - rec["return"].amin(-1, keepdim=True)  # the "shift" transform
    want_mu, want_sigma = statistics_rwr_update(stats, length, u.log() + want_lw)
    torch.testing.assert_close(params.mu, want_mu, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(params.sigma, want_sigma.clamp_min(params.sigma_floor), rtol=1e-10, atol=1e-12)


def test_iw_reinforce_ob_trains_on_episodes_that_end_early(tmp_path):
    """From the CLI's config, the normaliser on: the stored records carry their length and the
    statistics only (the window keeps every iteration: no per-step entries), and the evaluation
    scores the Gaussian policy and its mean action."""
    res = train(compose_cfg(*PENDULUM, "algo=iw_reinforce_ob", "env.normalize_obs=true", "iterations=3"),
                run_dir=str(tmp_path))
    assert res.params["mu"].shape == (2, 5, 1) and torch.isfinite(res.expected_return).all()
    assert float(res.expected_return.min()) >= 1.0 and float(res.expected_return.max()) < 200
    assert torch.isfinite(res.mean_policy_return).all()
    ckpt = latest_checkpoint(str(tmp_path))
    data = ckpt["store"]["data"]
    rows = data["length"].shape[0]  # the iterations since the normaliser's last clearing, 6 records each
    assert rows % 6 == 0 and data["length"].shape == (rows, 2) and int(data["length"].max()) < 200
    assert all(v.shape[:2] == (rows, 2) and v.ndim <= 4 for v in data.values())
    assert data["features_gram"].shape == (rows, 2, 5, 5) and "features" not in data
    lengths = [v for tag, _, v in ckpt["history"] if tag == "train/episode_length"]
    assert len(lengths) == 3 and all(1 <= v < 200 for v in lengths)


@pytest.mark.parametrize("algo", [("algo=tiw_enac",), ("algo=tiw_enac", "algo.weighting=none", "algo.truncation=null"),
                                  ("algo=rwr",), ("algo=r3",)], ids=["tiw_enac", "enac", "rwr", "r3"])
def test_the_natural_and_em_methods_train_on_episodes_that_end_early(tmp_path, algo):
    """eNAC, TIW-eNAC, RWR and R³ from the CLI's config, the normaliser on: finite evaluations that
    stay below the 200-step cap, the updates move (M, σ), the store keeps lengths and statistics."""
    res = train(compose_cfg(*PENDULUM, *algo, "env.normalize_obs=true", "iterations=3"), run_dir=str(tmp_path))
    assert torch.isfinite(res.expected_return).all() and torch.isfinite(res.mean_policy_return).all()
    assert float(res.expected_return.min()) >= 1.0 and float(res.expected_return.max()) < 200
    ckpt = latest_checkpoint(str(tmp_path))
    data = ckpt["store"]["data"]  # empty where the normaliser's last refresh cleared the store (RWR's window of 1)
    assert "features" not in data and (not data or int(data["length"].max()) < 200)
    lengths = [v for tag, _, v in ckpt["history"] if tag == "train/episode_length"]
    assert len(lengths) == 3 and all(1 <= v < 200 for v in lengths)
    assert bool(res.params["mu"].abs().gt(0).any())  # from M = 0


@pytest.mark.parametrize("algo", ["rwr", "r3"])
def test_the_em_fit_acts_as_fitted_after_the_normaliser_moves(tmp_path, algo):
    """RWR's and R³'s M̂ is fitted on the features of the map the records ran under (at the first
    iteration the identity: the normaliser has seen nothing); the refresh after the update moves
    the map (InvertedPendulum's states have std ~0.05), and M is re-expressed in the new one. So the
    evaluation after the update, under the new map, scores the same policy as a run without a
    normaliser: the same returns. Applied as is, M̂ acted on states ~20× larger: the mean policy fell
    in ~4 steps where it stood ~18 (seed 100)."""
    args = (*PENDULUM, f"algo={algo}", "iterations=1", "trials=1", "episodes=10", "eval_episodes=3", "seed=100")
    plain = train(compose_cfg(*args, "env.normalize_obs=false"), run_dir=str(tmp_path / "plain"))
    moved = train(compose_cfg(*args, "env.normalize_obs=true"), run_dir=str(tmp_path / "moved"))
    shift = [v for tag, _, v in latest_checkpoint(str(tmp_path / "moved"))["history"] if tag == "diag/normalizer_shift"]
    assert shift[0] > 1.0  # the map did move
    assert torch.equal(plain.mean_policy_return, moved.mean_policy_return)
    assert torch.equal(plain.expected_return, moved.expected_return)
    assert float(plain.mean_policy_return[-1].min()) > 10.0


def test_the_losses_refuse_lengths_without_the_statistics():
    td = _records()
    td = td.exclude("features_gram", "features_action", "action_sq")
    params = LinearGaussianPolicyParams(torch.zeros(1, 2, 1, dtype=D64), 1.0)
    for update in (GaussianReinforceLoss(params), EpisodicNACLoss(params).forward,
                   RewardWeightedRegression(params).step):
        with pytest.raises(KeyError, match="need the trajectory statistics"):
            update(td)


def _records():
    f = torch.ones(1, 3, 4, 2, dtype=D64)
    a = torch.ones(1, 3, 4, 1, dtype=D64)
    s = trajectory_statistics(a, f)
    return TensorDict({"features": f, "action": a, "return": torch.zeros(1, 3, dtype=D64), "length": torch.tensor([[4, 2, 1]]),
                       "features_gram": s.gram, "features_action": s.features_action, "action_sq": s.action_sq,
                       "iteration": torch.zeros(1, 3, dtype=torch.int64)}, batch_size=[1, 3])


@pytest.mark.parametrize("algo", ["reinforce_ob", "tiw_enac", "r3"])
def test_a_resumed_gym_reinforce_run_is_bit_identical(tmp_path, algo):
    """The action noise per collection from (seed, "action", iteration), the evaluation's from
    (seed, "eval_action", iteration), the normaliser in the checkpoint; for the gradient, natural
    and EM updates."""
    args = (*PENDULUM, "iterations=4", "checkpoint_every=2", "env.normalize_obs=true", f"algo={algo}")
    ref = train(compose_cfg(*args), run_dir=str(tmp_path / "ref"))
    cut = tmp_path / "cut"
    train(compose_cfg(*args), run_dir=str(cut))
    os.remove(cut / "checkpoints" / "ckpt_00000004.pt")
    res = train(compose_cfg(*args, f"resume={cut}"))
    for k in ref.params:
        assert torch.equal(ref.params[k], res.params[k]), k
    assert torch.equal(ref.expected_return, res.expected_return) and torch.equal(ref.mean_policy_return, res.mean_policy_return)
    assert latest_checkpoint(str(tmp_path / "ref"))["history"] == latest_checkpoint(str(cut))["history"]
    other = train(compose_cfg(*args, "seed=1"), run_dir=str(tmp_path / "seed1"))
    assert not torch.equal(ref.params["mu"], other.params["mu"])
