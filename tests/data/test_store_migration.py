"""A REINFORCE store saved before records carried their trajectory statistics still loads, and
the records it collects next fit it (pgpe_rl.data.store._add_trajectory_statistics)."""

from __future__ import annotations

import torch

from pgpe_rl.collectors import collect_gaussian
from pgpe_rl.data import EpisodeStore
from pgpe_rl.envs import IdentityFeatures, ToyEnv
from pgpe_rl.estimators.reinforce import trajectory_statistics

STATS = ("features_gram", "features_action", "action_sq")


def _records(iteration: int):
    env = ToyEnv(2 * 3, dtype=torch.float64, seed=iteration)
    mu = torch.full((2, 1, 1), 0.3, dtype=torch.float64)
    sigma = torch.full((2, 1), 0.5, dtype=torch.float64)
    return collect_gaussian(env, IdentityFeatures(1), mu, sigma, horizon=7, gamma=0.9, iteration=iteration,
                            generator=torch.Generator().manual_seed(iteration)).records


def test_old_store_gets_the_statistics_on_load_and_takes_new_records(tmp_path):
    old = EpisodeStore()
    for it in range(2):
        rec = _records(it)
        old.add(rec.exclude(*STATS))  # as written before the statistics existed
    payload = old.state_dict()
    new = EpisodeStore()
    new.load_state_dict(payload)
    window = new.read()
    want = trajectory_statistics(window["action"].to(torch.float64), window["features"].to(torch.float64))
    assert torch.equal(window["features_gram"], want.gram)
    assert torch.equal(window["features_action"], want.features_action)
    assert torch.equal(window["action_sq"], want.action_sq)
    # the statistics are what the collector itself stores for the same episodes ([*B, n] reads)
    fresh = _records(0)
    for key in STATS:
        assert torch.equal(window[key][:, :3], fresh[key])
    new.add(_records(2))  # the next iteration's records, which carry them: same schema
    assert new.read().shape == (2, 9)


def test_a_store_with_statistics_loads_unchanged():
    store = EpisodeStore()
    store.add(_records(0))
    again = EpisodeStore()
    again.load_state_dict(store.state_dict())
    assert (again.read() == store.read()).all()
