"""Collection by TorchRL's collectors (pgpe_rl.collectors.torchrl_collect): episodes that end early
against a hand loop over gymnasium itself (same seed, same θ), clipping, records in the store and
their importance weights, the normaliser, one θ per episode with K worker processes and with Ray,
and no process per episode by default."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium", reason="Gymnasium is not installed (pip install 'pgpe_rl[gym]')")

from pgpe_rl.collectors import EpisodeCollector, collect_episodes, episode_policy  # noqa: E402
from pgpe_rl.data import EpisodeStore  # noqa: E402
from pgpe_rl.distributions import GaussianHyperPolicy  # noqa: E402
from pgpe_rl.envs import IdentityBiasFeatures, make_gym_env  # noqa: E402
from pgpe_rl.estimators import hyper_log_prob, log_importance_weights  # noqa: E402
from pgpe_rl.objectives import PGPELoss  # noqa: E402

from . import _gym_workers as G  # noqa: E402
from ._workers import descendants, wait_for_no_descendants  # noqa: E402


def hand_episode(env_id, seed, theta, horizon, *, resets_before=0, clip=True, max_episode_steps=None):
    """One episode of a = clip(Θᵀ[s; 1]) on gymnasium.make(env_id) directly: (obs, actions, rewards, ended)."""
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    env = gym.make(env_id, **kwargs)
    obs, _ = env.reset(seed=seed)
    for _ in range(resets_before):
        obs, _ = env.reset()
    k = env.action_space.shape[0]
    w = np.asarray(theta, dtype=np.float64).reshape(-1, k)
    observations, actions, rewards, ended = [], [], [], False
    for _ in range(horizon):
        a = np.append(np.asarray(obs, dtype=np.float64), 1.0) @ w
        if clip:
            a = np.clip(a, env.action_space.low, env.action_space.high)
        a = a.astype(env.action_space.dtype)
        observations.append(np.asarray(obs, dtype=np.float64))
        actions.append(a)
        obs, r, terminated, truncated, _ = env.step(a)
        rewards.append(float(r))
        if terminated or truncated:
            ended = True
            break
    env.close()
    return np.array(observations), np.array(actions), np.array(rewards), ended


def assert_record_is_the_hand_episode(record, hand, gamma, horizon):
    observations, actions, rewards, _ = hand
    length = len(rewards)
    traj = record["trajectory"]
    assert record["length"].item() == length
    assert traj["mask"].tolist() == [True] * length + [False] * (horizon - length)
    assert torch.equal(traj["observation"][:length], torch.from_numpy(observations))
    assert torch.equal(traj["action"][:length], torch.from_numpy(actions))
    assert torch.equal(traj["reward"][:length], torch.from_numpy(rewards))
    # nothing after the end: zeros, whatever the env did there
    assert not traj["observation"][length:].any() and not traj["action"][length:].any() and not traj["reward"][length:].any()
    want = sum(gamma**t * r for t, r in enumerate(rewards))
    assert record["return"].item() == pytest.approx(want, rel=1e-12, abs=1e-12)


def _theta(gen, shape, scale):
    return scale * torch.randn(*shape, generator=gen, dtype=torch.float64)


def test_early_terminating_episodes_match_gymnasium(gen):
    """InvertedPendulum-v5 ends when the pole falls: each record is the episode up to its end,
    with its own θ; the second collection is each env's second episode (its second reset)."""
    n, horizon, gamma = 3, 1000, 0.99
    env = make_gym_env("InvertedPendulum-v5", n, seed=7)
    policy = episode_policy(env, IdentityBiasFeatures(4), n)
    with EpisodeCollector(env, policy, horizon=horizon) as collector:
        for it in range(2):
            theta = _theta(gen, (n, 5), 0.3)
            batch = collector.collect(theta, gamma=gamma, iteration=it)
            records = batch.records
            assert records.batch_size == (n,) and torch.equal(records["theta"], theta)
            assert records["iteration"].tolist() == [it] * n
            assert (records["length"] < horizon).all()  # they did end early
            for e in range(n):
                hand = hand_episode("InvertedPendulum-v5", 7 + e, theta[e].numpy(), horizon, resets_before=it)
                assert hand[3]
                assert_record_is_the_hand_episode(records[e], hand, gamma, horizon)
            torch.testing.assert_close(batch.returns, records["return"], rtol=0, atol=0)


def test_hopper_mujoco_matches_gymnasium(gen):
    n, horizon, gamma = 2, 300, 1.0
    env = make_gym_env("Hopper-v5", n, seed=3)
    theta = _theta(gen, (n, 12 * 3), 0.05)
    batch = collect_episodes(env, IdentityBiasFeatures(11), theta, horizon=horizon, gamma=gamma)
    for e in range(n):
        hand = hand_episode("Hopper-v5", 3 + e, theta[e].numpy(), horizon)
        assert_record_is_the_hand_episode(batch.records[e], hand, gamma, horizon)
    env.close()


def test_mountain_car_charges_its_cost_on_the_clipped_action():
    """a = 1000·ẋ (bang-bang once clipped) reaches the goal, which ends the episode; the env
    charges 0.1·a² on the action it receives, so clipping changes the return."""
    horizon, gamma = 999, 1.0
    theta = torch.tensor([[0.0, 1000.0, 0.0]], dtype=torch.float64)
    out = {}
    for clip in (True, False):
        env = make_gym_env("MountainCarContinuous-v0", 1, seed=5)
        batch = collect_episodes(env, IdentityBiasFeatures(2), theta, horizon=horizon, gamma=gamma, clip_actions=clip)
        hand = hand_episode("MountainCarContinuous-v0", 5, theta[0].numpy(), horizon, clip=clip)
        assert hand[3] and len(hand[2]) < horizon  # the goal was reached: an early end
        assert_record_is_the_hand_episode(batch.records[0], hand, gamma, horizon)
        out[clip] = batch.returns[0].item()
        if clip:
            assert batch.records["trajectory", "action"].abs().max().item() == 1.0
        env.close()
    assert out[True] > 90.0 > out[False]  # +100 for the goal, −0.1 per step at |a| = 1 at most


def test_pendulum_runs_to_the_horizon_or_its_time_limit(gen):
    """Pendulum-v1 never terminates: T = 30 gives 30 steps; T = 250 stops at its 200-step
    TimeLimit (truncated), the record padded to 250."""
    theta = _theta(gen, (2, 4), 0.5)
    for horizon, length in ((30, 30), (250, 200)):
        env = make_gym_env("Pendulum-v1", 2, seed=1)
        batch = collect_episodes(env, IdentityBiasFeatures(3), theta, horizon=horizon, gamma=0.9)
        assert batch.records["length"].tolist() == [length, length]
        assert batch.records["trajectory", "mask"].sum(-1).tolist() == [length, length]
        for e in range(2):
            hand = hand_episode("Pendulum-v1", 1 + e, theta[e].numpy(), horizon)
            assert_record_is_the_hand_episode(batch.records[e], hand, 0.9, horizon)
        env.close()


@pytest.mark.parametrize("chunk", [None, 4, 5])
def test_a_generic_env_auto_reset_into_a_second_episode_keeps_the_first_only(gen, chunk):
    """CountdownEnv (not ours: the collector resets its done slots into new episodes that earn a
    bonus) with a = clip(c_e): episode e's return is Σ_{t<L(e)} γ^t clip(c_e), no bonus leaked,
    in chunks of any size; a second collection runs the new θ from a fresh start."""
    n, horizon, gamma = 6, 12, 0.9
    env = G.countdown(n)
    policy = episode_policy(env, IdentityBiasFeatures(2), n)
    with EpisodeCollector(env, policy, horizon=horizon, chunk=chunk) as collector:
        for it in range(2):
            bias = torch.tensor([1.0, -2.0, 20.0, 0.5, -30.0, 3.0], dtype=torch.float64) * (it + 1)
            theta = torch.zeros(n, 3, dtype=torch.float64)
            theta[:, 2] = bias
            records = collector.collect(theta.reshape(2, 3, 3), gamma=gamma, iteration=it).records
            lengths = [G.countdown_length(e) for e in range(n)]
            assert records["length"].reshape(-1).tolist() == lengths
            # the collection stopped after the batch in which the last episode (L = 7) ended
            size = min(horizon, chunk or 50)
            assert env.steps == (it + 1) * (math.ceil(max(lengths) / size) * size if size < horizon else horizon)
            for e in range(n):
                a = float(torch.tensor(bias[e].clamp(-10, 10).item(), dtype=torch.float32))
                want = sum(gamma**t * a for t in range(lengths[e]))
                assert records["return"].reshape(-1)[e].item() == pytest.approx(want, rel=1e-12)
                steps = records["trajectory", "observation"].reshape(n, horizon, 2)[e, :, 0]
                assert steps[: lengths[e]].tolist() == list(range(lengths[e]))


def test_records_store_with_their_mask_and_weigh_by_theta_only(gen):
    """Variable-length records go through the store unchanged; log w = log p(θ|ρ) − log p(θ|ρ′),
    the same for two episodes of one θ that lasted differently long; PGPELoss reads the window."""
    trials, n, horizon = 2, 4, 1000
    env = make_gym_env("InvertedPendulum-v5", trials * n, seed=11)
    hp = GaussianHyperPolicy(torch.zeros(trials, 5, dtype=torch.float64), tau=0.3)
    policy = episode_policy(env, IdentityBiasFeatures(4), trials * n)
    store = EpisodeStore(window=2)
    with EpisodeCollector(env, policy, horizon=horizon) as collector:
        for it in range(3):
            theta = hp.sample(n, generator=gen)
            theta[:, 1] = theta[:, 0]  # one θ, two episodes (different initial states)
            drawn = hp.eta.detach().clone()
            batch = collector.collect(theta, gamma=1.0, iteration=it, eta=hp.eta.detach(), tau=hp.tau.detach())
            store.add(batch.records)
            with torch.no_grad():
                hp.eta.add_(0.05)
    # the last batch's sampler is the ρ′ that drew it, not the ρ stepped in place since
    assert torch.equal(batch.records["sampler_eta"], drawn.unsqueeze(1).expand(trials, n, 5))
    window = store.read()
    assert window.batch_size == (trials, 2 * n) and window["iteration"][0].tolist() == [1] * n + [2] * n
    assert torch.equal(window["trajectory", "mask"][:, n:], batch.records["trajectory", "mask"])
    assert torch.equal(window["length"][:, n:], batch.records["length"])
    assert torch.equal(window["trajectory", "mask"].sum(-1), window["length"])
    log_w = log_importance_weights(window["theta"], hp.eta.detach(), hp.tau.detach(), window["sample_log_prob"])
    # each record under the ρ′ that drew it: *B = (trials, records), one sample each
    log_q = hyper_log_prob(window["theta"].unsqueeze(-2), window["sampler_eta"], window["sampler_tau"]).squeeze(-1)
    want = hyper_log_prob(window["theta"], hp.eta.detach(), hp.tau.detach()) - log_q
    torch.testing.assert_close(log_w, want, rtol=1e-12, atol=1e-12)
    assert (window["length"][:, 0] != window["length"][:, 1]).any()  # the two episodes of one θ differ ...
    assert torch.equal(log_w[:, 0], log_w[:, 1]) and torch.equal(log_w[:, n], log_w[:, n + 1])  # ... not their weight
    assert not torch.equal(log_w[:, 0], torch.zeros(trials))
    out = PGPELoss(hp, baseline="optimal", weighting="importance")(window)
    assert torch.isfinite(out["loss_pgpe"]).all()
    lean = EpisodeStore(window=2, keep_trajectories=False)
    lean.add(batch.records)
    assert "trajectory" not in lean.read().keys() and torch.equal(lean.read()["length"], batch.records["length"])


def test_normaliser_is_frozen_per_collection_recorded_and_applied_identically_in_evaluation(gen):
    n, horizon = 4, 1000
    train_env = make_gym_env("InvertedPendulum-v5", n, seed=2)
    eval_env = make_gym_env("InvertedPendulum-v5", n, seed=2)
    policy = episode_policy(train_env, IdentityBiasFeatures(4), n, normalize_obs=True)
    norm = policy.normalizer
    evaluation = episode_policy(eval_env, IdentityBiasFeatures(4), n, normalizer=norm)
    assert evaluation.normalizer is norm
    theta = _theta(gen, (n, 5), 0.3)
    with EpisodeCollector(train_env, policy, horizon=horizon) as train, EpisodeCollector(eval_env, evaluation, horizon=horizon) as ev:
        first = train.collect(theta, gamma=1.0).records
        assert torch.equal(first["obs_loc"], torch.zeros(n, 4, dtype=torch.float64))  # identity at first
        assert torch.equal(first["obs_scale"], torch.ones(n, 4, dtype=torch.float64))
        assert norm.count.item() == first["length"].sum().item()  # the collected states, masked
        states = first["trajectory", "observation"][first["trajectory", "mask"]]
        torch.testing.assert_close(norm.mean[0], states.mean(0), rtol=1e-12, atol=1e-15)
        # the running statistics moved, the applied map did not: still the identity
        frozen = ev.collect(theta, gamma=1.0, update_normalizer=False).records
        assert torch.equal(frozen["obs_loc"], first["obs_loc"]) and torch.equal(frozen["obs_scale"], first["obs_scale"])
        assert torch.equal(frozen["trajectory", "action"], first["trajectory", "action"])  # same seeds, same map
        norm.refresh()
        count = norm.count.clone()
        second = train.collect(theta, gamma=1.0).records
        evaluated = ev.collect(theta, gamma=1.0, update_normalizer=False).records
        assert torch.equal(norm.count, count + second["length"].sum())  # eval added nothing
        assert torch.equal(second["obs_loc"][0], norm.loc[0]) and torch.equal(second["obs_scale"][0], norm.scale[0])
        # same θ, same initial states, same frozen map: the same episodes, bit for bit
        for key in ("length", "return", ("trajectory", "action"), ("trajectory", "observation")):
            assert torch.equal(evaluated[key], second[key])
    # the policy's state_dict (θ table and normaliser) is what a checkpoint restores
    restored = episode_policy(train_env, IdentityBiasFeatures(4), n, normalize_obs=True)
    restored.load_state_dict(policy.state_dict())
    s = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    assert torch.equal(restored.act(s)["action"], policy.act(s)["action"])
    assert torch.equal(restored.normalizer.m2, norm.m2)


def test_each_trial_normalises_with_its_own_statistics(gen):
    """Two trials of two episodes: each trial's normaliser sees its own episodes' states only,
    its records carry its own (loc, scale), and a collection is the same whatever the other
    trial's statistics are."""
    trials, n, horizon = 2, 2, 1000
    env = make_gym_env("InvertedPendulum-v5", trials * n, seed=4)
    policy = episode_policy(env, IdentityBiasFeatures(4), trials * n, normalize_obs=True, trials=trials)
    norm = policy.normalizer
    theta = _theta(gen, (trials, n, 5), 0.3)
    with EpisodeCollector(env, policy, horizon=horizon) as collector:
        first = collector.collect(theta, gamma=1.0).records
        for b in range(trials):
            states = first[b]["trajectory", "observation"][first[b]["trajectory", "mask"]]
            assert norm.count[b].item() == states.shape[0]
            torch.testing.assert_close(norm.mean[b], states.mean(0), rtol=1e-12, atol=1e-15)
        norm.refresh()
        env.set_seed(4)
        second = collector.collect(theta, gamma=1.0, update_normalizer=False).records
        assert torch.equal(second["obs_loc"], norm.loc.unsqueeze(1).expand(trials, n, 4))
        with torch.no_grad():  # move trial 1's map: trial 0's episodes do not change
            norm.loc[1] += 1.0
        env.set_seed(4)
        third = collector.collect(theta, gamma=1.0, update_normalizer=False).records
    assert torch.equal(third[0]["trajectory", "action"], second[0]["trajectory", "action"])
    assert not torch.equal(third[1]["trajectory", "action"], second[1]["trajectory", "action"])
    with pytest.raises(ValueError, match="the normaliser's 3 trials must divide the 4 episodes"):
        episode_policy(env, IdentityBiasFeatures(4), 4, normalize_obs=True, trials=3)


def test_a_remapped_record_is_what_its_theta_earns_under_the_new_map(gen):
    """Collect under map 1, refresh to map 2, remap the records: running the remapped θ′ under
    map 2 from the same initial states gives the same episodes (so the stored return is θ′'s)."""
    from pgpe_rl.envs import remap_records

    n, horizon = 4, 1000
    env = make_gym_env("InvertedPendulum-v5", n, seed=9)
    policy = episode_policy(env, IdentityBiasFeatures(4), n, normalize_obs=True)
    with EpisodeCollector(env, policy, horizon=horizon) as collector:
        collector.collect(_theta(gen, (n, 5), 0.3), gamma=1.0)
        policy.normalizer.refresh()  # map 1
        env.set_seed(9)
        theta = _theta(gen, (n, 5), 1.0)
        first = collector.collect(theta, gamma=1.0).records
        assert policy.normalizer.refresh().item() > 0.1  # map 2 differs
        remapped = remap_records(first, policy.normalizer, action_dim=1)
        env.set_seed(9)
        again = collector.collect(remapped["theta"], gamma=1.0, update_normalizer=False).records
    assert torch.equal(again["length"], first["length"])
    torch.testing.assert_close(again["return"], first["return"], rtol=0, atol=0)
    torch.testing.assert_close(again["trajectory", "action"], first["trajectory", "action"], rtol=1e-6, atol=1e-6)


def test_one_normaliser_shared_by_the_trials_records_and_remaps_for_all(gen):
    """A normaliser of one set of statistics (``trials`` left at 1) for θ of two trials: every
    record carries the shared map, and records of both trials remap to what they earn under the
    next map."""
    from pgpe_rl.envs import remap_records

    trials, n, horizon = 2, 2, 1000
    env = make_gym_env("InvertedPendulum-v5", trials * n, seed=5)
    policy = episode_policy(env, IdentityBiasFeatures(4), trials * n, normalize_obs=True)
    norm = policy.normalizer
    assert norm.trials == 1
    with EpisodeCollector(env, policy, horizon=horizon) as collector:
        first = collector.collect(_theta(gen, (trials, n, 5), 0.3), gamma=1.0).records
        assert norm.count.item() == first["length"].sum().item()  # both trials' states, in one
        norm.refresh()
        env.set_seed(5)
        second = collector.collect(_theta(gen, (trials, n, 5), 1.0), gamma=1.0).records
        assert torch.equal(second["obs_loc"], norm.loc.expand(trials, n, 4))
        assert norm.refresh().item() > 0.01  # the next map
        remapped = remap_records(second, norm, action_dim=1)
        assert torch.equal(remapped["obs_loc"], norm.loc.expand(trials, n, 4))
        env.set_seed(5)
        again = collector.collect(remapped["theta"], gamma=1.0, update_normalizer=False).records
    assert torch.equal(again["length"], second["length"])
    torch.testing.assert_close(again["return"], second["return"], rtol=0, atol=0)


def test_no_process_is_started_by_default(gen):
    before = descendants()
    env = make_gym_env("Hopper-v5", 10, seed=0)
    policy = episode_policy(env, IdentityBiasFeatures(11), 10)
    with EpisodeCollector(env, policy, horizon=50) as collector:
        collector.collect(_theta(gen, (10, 36), 0.05), gamma=1.0)
        assert not descendants() - before  # none started (one left by an earlier test may end meanwhile)
    env.close()


def test_k_worker_processes_collect_the_one_process_bits(gen):
    """MultiSyncCollector, 2 workers of 2 episodes: θ reaches each worker's slots through the
    weight update, and the records equal one process' bit for bit, collection after collection."""
    n, horizon = 4, 400
    factory = functools.partial(make_gym_env, "InvertedPendulum-v5", seed=0)
    thetas = [_theta(gen, (n, 5), 0.3) for _ in range(2)]
    results = {}
    before = descendants()
    for workers in (1, 2):
        policy = episode_policy(factory(1), IdentityBiasFeatures(4), n)
        with EpisodeCollector(factory, policy, horizon=horizon, workers=workers) as collector:
            results[workers] = [collector.collect(t, gamma=0.99, iteration=i).records for i, t in enumerate(thetas)]
            if workers > 1:
                assert len(descendants() - before) >= workers
    assert not wait_for_no_descendants(before)
    for single, multi in zip(results[1], results[2]):
        assert set(single.keys(True, True)) == set(multi.keys(True, True))
        for key in single.keys(True, True):
            assert torch.equal(single[key], multi[key]), key
    assert not torch.equal(results[2][0]["length"], results[2][1]["length"])


def test_k_workers_of_a_generic_env():
    n, horizon = 4, 10
    theta = torch.zeros(n, 3, dtype=torch.float64)
    theta[:, 2] = torch.tensor([1.0, 2.0, 3.0, 4.0])
    policy = episode_policy(G.countdown(1), IdentityBiasFeatures(2), n)
    with EpisodeCollector(G.countdown, policy, horizon=horizon, workers=2, chunk=3) as collector:
        records = collector.collect(theta, gamma=1.0).records
    assert records["length"].tolist() == [G.countdown_length(e) for e in range(n)]
    assert records["return"].tolist() == [c * G.countdown_length(e) for e, c in enumerate([1.0, 2.0, 3.0, 4.0])]


def test_ray_actors_collect_the_one_process_bits(local_ray, gen):
    n, horizon = 4, 200
    thetas = [_theta(gen, (n, 5), 0.3) for _ in range(2)]
    results = {}
    for workers, backend in ((1, "local"), (2, "ray")):
        policy = episode_policy(G.inverted_pendulum(1), IdentityBiasFeatures(4), n)
        with EpisodeCollector(G.inverted_pendulum, policy, horizon=horizon, workers=workers, backend=backend) as collector:
            results[workers] = [collector.collect(t, gamma=0.99, iteration=i).records for i, t in enumerate(thetas)]
    for single, multi in zip(results[1], results[2]):
        for key in single.keys(True, True):
            assert torch.equal(single[key], multi[key]), key


def test_bad_input_names_the_field():
    env = G.countdown(4)
    policy = episode_policy(env, IdentityBiasFeatures(2), 4)
    with pytest.raises(ValueError, match=r"collector\.workers=3 must divide the 4 parallel episodes"):
        EpisodeCollector(G.countdown, policy, horizon=5, workers=3)
    with pytest.raises(ValueError, match=r"collector\.workers must be an int >= 1"):
        EpisodeCollector(G.countdown, policy, horizon=5, workers=0)
    with pytest.raises(ValueError, match=r"collector\.backend must be 'local' or 'ray'"):
        EpisodeCollector(G.countdown, policy, horizon=5, workers=2, backend="slurm")
    with pytest.raises(ValueError, match=r"the env must have batch \[E\] = \[4\]"):
        EpisodeCollector(G.countdown(3), policy, horizon=5)
    with EpisodeCollector(env, policy, horizon=5) as collector:
        with pytest.raises(ValueError, match=r"prod\(B\)·N = 4 episodes"):
            collector.collect(torch.zeros(3, 3, dtype=torch.float64), gamma=1.0)
        with pytest.raises(ValueError, match="theta's last dimension must be d = 3"):
            collector.collect(torch.zeros(4, 2, dtype=torch.float64), gamma=1.0)
        with pytest.raises(ValueError, match="NaN or inf"):
            collector.collect(torch.full((4, 3), math.nan, dtype=torch.float64), gamma=1.0)
        with pytest.raises(ValueError, match=r"seed must be in \[0, 2\*\*32\); got 4294967296"):
            collector.set_seed(2**32)  # a worker would pass it to np.random.seed
        with pytest.raises(TypeError, match="seed must be an int"):
            collector.set_seed(True)


def test_an_env_without_a_flat_observation_gets_the_transform_that_fixes_it():
    """Any TorchRL env: the policy reads one flat 'observation' per slot. An env that names it
    otherwise, or shapes it otherwise, gets an error naming the TorchRL transform, and that
    transform, applied as printed, makes the env collect."""
    from torchrl.envs import CatTensors, Compose, FlattenObservation, RenameTransform, TransformedEnv, UnsqueezeTransform

    n = 4
    lengths = [G.countdown_length(e) for e in range(n)]
    renamed = TransformedEnv(G.countdown(n), RenameTransform(in_keys=["observation"], out_keys=["state"]))
    with pytest.raises(ValueError, match=r"no 'observation' entry \(it has \['state'\]\).*CatTensors\(in_keys=\['state'\], out_key='observation'\)"):
        episode_policy(renamed, IdentityBiasFeatures(2), n)
    nested = TransformedEnv(G.countdown(n), UnsqueezeTransform(-1, in_keys=["observation"]))
    with pytest.raises(ValueError, match=r"shape \(2, 1\) per slot.*FlattenObservation\(-2, -1, in_keys=\['observation'\]\)"):
        episode_policy(nested, IdentityBiasFeatures(2), n)
    fixed = [  # the same envs with the printed transform appended
        TransformedEnv(G.countdown(n), Compose(RenameTransform(in_keys=["observation"], out_keys=["state"]),
                                               CatTensors(in_keys=["state"], out_key="observation"))),
        TransformedEnv(G.countdown(n), Compose(UnsqueezeTransform(-1, in_keys=["observation"]),
                                               FlattenObservation(-2, -1, in_keys=["observation"]))),
    ]
    theta = torch.zeros(n, 3, dtype=torch.float64)
    theta[:, 2] = 2.0  # a = 2 each step: the return is 2 L
    for env in fixed:
        policy = episode_policy(env, IdentityBiasFeatures(2), n)
        with EpisodeCollector(env, policy, horizon=10) as collector:
            records = collector.collect(theta, gamma=1.0).records
        assert records["length"].tolist() == lengths
        assert records["return"].tolist() == [2.0 * length for length in lengths]


def test_an_env_of_one_episode_at_a_time_is_told_how_to_batch_it():
    from torchrl.envs import GymEnv, SerialEnv

    single = GymEnv("InvertedPendulum-v5")
    policy = episode_policy(single, IdentityBiasFeatures(4), 2)
    with pytest.raises(ValueError, match=r"batch \[E\] = \[2\].*got \(\).*SerialEnv\(2, make_env\).*make_gym_env\(id, 2\)"):
        EpisodeCollector(single, policy, horizon=5)
    single.close()
    batched = SerialEnv(2, functools.partial(GymEnv, "InvertedPendulum-v5"))
    policy = episode_policy(batched, IdentityBiasFeatures(4), 2)
    theta = torch.zeros(2, 5, dtype=torch.float64)
    with EpisodeCollector(batched, policy, horizon=5) as collector:
        records = collector.collect(theta, gamma=1.0).records
    assert records["length"].tolist() == [5, 5]  # θ = 0 holds the pole for 5 steps
    assert records["return"].tolist() == [5.0, 5.0]
    batched.close()


def test_the_slots_of_a_serial_env_start_apart_and_k_workers_give_the_one_process_bits(gen):
    """A SerialEnv factory (under a transform): TorchRL's set_seed(seed, static_seed=True), what
    the collectors pass, gives every sub-env the same seed, so before session 41 every episode of a
    collection began from one state; and 2 workers drew other starts than one process (TorchRL's
    multi-process collector resets its envs after seeding them, the one-process one did not).
    Slot j of the collection now gets seed + j (as a Gymnasium slot of make_gym_env does): the
    starts differ, a seed repeats them, and 2 workers of 2 slots collect the one-process bits."""
    n, horizon = 4, 5
    theta = _theta(gen, (n, 4), 0.3)
    results = {}
    for workers in (1, 2):
        policy = episode_policy(G.serial_pendulum(1), IdentityBiasFeatures(3), n)
        with EpisodeCollector(G.serial_pendulum, policy, horizon=horizon, workers=workers) as collector:
            runs = []
            for seed in (7, 7, 8):
                collector.set_seed(seed)
                runs.append(collector.collect(theta, gamma=1.0).records)
        results[workers] = runs
    starts = results[1][0]["trajectory", "observation"][:, 0]  # [E, 3]
    assert len({tuple(row.tolist()) for row in starts}) == n, starts
    for key in results[1][0].keys(True, True):
        assert torch.equal(results[1][0][key], results[1][1][key]), key  # the same seed, the same episodes
        for single, multi in zip(results[1], results[2]):
            assert torch.equal(single[key], multi[key]), key
    assert not torch.equal(results[1][0]["return"], results[1][2]["return"])


def test_a_parallel_env_gets_the_slot_seeds_of_a_serial_one():
    """seed_slots_apart on a ParallelEnv (a process per slot: each worker seeded through TorchRL's
    "seed" message) gives slot j the seed + first_index + j a SerialEnv's sub-env j gets."""
    from torchrl.envs import GymEnv, ParallelEnv, SerialEnv

    from pgpe_rl.collectors.torchrl_collect import seed_slots_apart

    make = functools.partial(GymEnv, "Pendulum-v1")
    starts = {}
    for name, env in (("serial", SerialEnv(2, make)), ("parallel", ParallelEnv(2, make, mp_start_method="spawn"))):
        seed_slots_apart(env, first_index=3)
        env.set_seed(5, static_seed=True)
        starts[name] = env.reset()["observation"]
        env.close()
    assert torch.equal(starts["serial"], starts["parallel"])
    assert not torch.equal(starts["serial"][0], starts["serial"][1])
    one = SerialEnv(1, make)  # slot 1 of first_index 3 is slot 0 of first_index 4
    seed_slots_apart(one, first_index=4)
    one.set_seed(5, static_seed=True)
    assert torch.equal(one.reset()["observation"][0], starts["serial"][1])
    one.close()


def test_a_serial_env_passed_in_gets_its_own_set_seed_back_at_shutdown(gen):
    """An EnvBase instance is the caller's: the collector gives its SerialEnv slot seeds while it
    runs (the episodes start apart) and TorchRL's set_seed back at shutdown (before, the
    replacement stayed on the caller's env)."""
    from torchrl.envs import GymEnv, SerialEnv

    env = SerialEnv(3, functools.partial(GymEnv, "Pendulum-v1"))
    policy = episode_policy(env, IdentityBiasFeatures(3), 3)
    with EpisodeCollector(env, policy, horizon=3) as collector:
        assert "set_seed" in env.__dict__
        collector.set_seed(4)
        starts = collector.collect(_theta(gen, (3, 4), 0.3), gamma=1.0).records["trajectory", "observation"][:, 0]
    assert len({tuple(r.tolist()) for r in starts}) == 3
    assert "set_seed" not in env.__dict__
    env.set_seed(0, static_seed=True)  # TorchRL's own: every sub-env the same seed
    obs = env.reset()["observation"]
    assert torch.equal(obs[0], obs[1]) and torch.equal(obs[1], obs[2])
    env.close()
