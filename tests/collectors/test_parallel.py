"""Parallel collection: the split, bits independent of the number of workers, worker deaths."""

from __future__ import annotations

import functools
import os

import pytest
import torch

from pgpe_rl.collectors import (
    CollectionKind,
    ShardedCollector,
    ShardPlan,
    WorkerDiedError,
    collect_gaussian,
    collect_linear,
)
from pgpe_rl.envs import IdentityFeatures, MountainCarEnv, MountainCarKernels, ToyEnv

from . import _workers as W
from .test_collect import assert_same_tensordict

M, N, T, GAMMA = 2, 6, 8, 0.9
KINDS = {"lin": CollectionKind("linear", M * N, T), "gauss": CollectionKind("gaussian", M * N, T)}
ENV_SEEDS = [11, 12, 13, 14]
ACTION_SEEDS = [21, 22, 23, 24]


def _toy_collector(shards, workers, backend, make_env=W.toy, **kw):
    return ShardedCollector(make_env, W.identity, KINDS, shards=shards, workers=workers, backend=backend, **kw)


def _linear(sc, iteration=3):
    theta = W.theta_for(M, N, 1)
    eta, tau = torch.zeros(M, 1, dtype=torch.float64), torch.ones(M, 1, dtype=torch.float64)
    return sc.linear("lin", theta, env_seeds=ENV_SEEDS[: sc.shards], gamma=GAMMA, iteration=iteration, eta=eta, tau=tau)


def _gaussian(sc, iteration=3):
    mu = torch.tensor([[[0.3]], [[-0.2]]], dtype=torch.float64)
    sigma = torch.tensor([[0.5], [1.5]], dtype=torch.float64)
    return sc.gaussian("gauss", mu, sigma, env_seeds=ENV_SEEDS[: sc.shards], action_seeds=ACTION_SEEDS[: sc.shards],
                       gamma=GAMMA, iteration=iteration)


def assert_same_batch(a, b):
    assert_same_tensordict(a.trajectories.contiguous(), b.trajectories.contiguous())
    assert_same_tensordict(a.records, b.records)
    assert torch.equal(a.returns, b.returns)


# ---------------------------------------------------------------------------- the split
def test_shard_plan_is_contiguous_balanced_and_grouped():
    plan = ShardPlan(episodes=10, shards=4, workers=3)
    assert plan.shard_bounds() == [(0, 3), (3, 6), (6, 8), (8, 10)]
    assert [list(plan.worker_shards(w)) for w in range(3)] == [[0, 1], [2], [3]]
    assert [plan.worker_bounds(w) for w in range(3)] == [(0, 6), (6, 8), (8, 10)]
    for bad in ((10, 4, 5), (3, 4, 1), (10, 4, 0)):
        with pytest.raises(ValueError, match="workers ≤ shards ≤ episodes"):
            ShardPlan(*bad)


def test_one_shard_is_the_in_process_collector_bit_for_bit():
    """S = 1: the same env seed, the same draws, the same records as collect_linear/_gaussian."""
    with _toy_collector(1, 1, "serial") as sc:
        lin, gauss = _linear(sc), _gaussian(sc)
    env = ToyEnv(M * N, seed=0)
    env.set_seed(ENV_SEEDS[0])
    theta = W.theta_for(M, N, 1)
    ref = collect_linear(env, IdentityFeatures(1), theta, horizon=T, gamma=GAMMA, iteration=3,
                         eta=torch.zeros(M, 1, dtype=torch.float64), tau=torch.ones(M, 1, dtype=torch.float64))
    assert_same_batch(lin, ref)
    env.set_seed(ENV_SEEDS[0])
    mu = torch.tensor([[[0.3]], [[-0.2]]], dtype=torch.float64)
    sigma = torch.tensor([[0.5], [1.5]], dtype=torch.float64)
    ref = collect_gaussian(env, IdentityFeatures(1), mu, sigma, horizon=T, gamma=GAMMA, iteration=3,
                           generator=torch.Generator().manual_seed(ACTION_SEEDS[0]))
    # one "trial" per episode inside a shard: the mean action is computed per episode there, and
    # the noise of randn([E, 1, 1, k]) has the layout of randn([M, N, 1, k])
    assert_same_batch(gauss, ref)


def test_deterministic_tasks_do_not_depend_on_the_number_of_shards():
    """Mountain car and a reach task draw nothing inside a rollout: any split, the same bits."""
    theta = W.theta_for(M, N, 12)
    kinds = {"lin": CollectionKind("linear", M * N, T)}
    batches = []
    for shards in (1, 3, 12):
        with ShardedCollector(W.mountain_car, W.kernels, kinds, shards=shards, workers=1, backend="serial") as sc:
            batches.append(sc.linear("lin", theta, env_seeds=[0] * shards, gamma=GAMMA))
    for b in batches[1:]:
        assert_same_batch(batches[0], b)
    ref = collect_linear(MountainCarEnv(M * N), MountainCarKernels(), theta, horizon=T, gamma=GAMMA)
    assert_same_batch(batches[0], ref)

    from pgpe_rl.policies import MLPPolicy

    mlp = {"lin": CollectionKind("linear", M * N, T, lambda phi, k: MLPPolicy(phi, [5], action_dim=k))}
    theta = 0.5 * W.theta_for(M, N, MLPPolicy(MountainCarKernels(), [5]).param_dim)
    out = []
    for shards in (1, 5):
        with ShardedCollector(W.mountain_car, W.kernels, mlp, shards=shards, workers=1, backend="serial") as sc:
            out.append(sc.linear("lin", theta, env_seeds=[0] * shards, gamma=GAMMA))
    assert_same_batch(out[0], out[1])

    from pgpe_rl.envs import HumanoidReachEnv

    reach = functools.partial(HumanoidReachEnv, "reach-4dof")
    kinds = {"lin": CollectionKind("linear", 6, 10)}
    theta = 0.3 * W.theta_for(1, 6, 8 * 4)
    out = []
    for shards in (1, 2):
        with ShardedCollector(lambda n: reach(num_envs=n), W.identity, kinds, shards=shards, workers=1, backend="serial") as sc:
            out.append(sc.linear("lin", theta, env_seeds=[0] * shards, gamma=GAMMA))
    assert_same_batch(out[0], out[1])


def test_on_a_stochastic_task_the_shards_are_the_units_of_randomness():
    """The toy draws noise per step: S shards draw from S generators, so S (not K) fixes the bits."""
    runs = {}
    for shards in (1, 2):
        with _toy_collector(shards, 1, "serial") as sc:
            runs[shards] = _linear(sc)
    assert not torch.equal(runs[1].returns, runs[2].returns)
    with _toy_collector(2, 1, "serial") as sc:
        assert_same_batch(_linear(sc), runs[2])


def test_inputs_are_checked_before_anything_is_sent():
    with _toy_collector(2, 1, "serial") as sc:
        with pytest.raises(ValueError, match="collects 12 episodes per call"):
            sc.linear("lin", W.theta_for(M, N + 1, 1), env_seeds=ENV_SEEDS[:2], gamma=GAMMA)
        with pytest.raises(ValueError, match="one seed per shard"):
            sc.linear("lin", W.theta_for(M, N, 1), env_seeds=ENV_SEEDS[:1], gamma=GAMMA)
        with pytest.raises(ValueError, match="is a 'gaussian' collection"):
            sc.linear("gauss", W.theta_for(M, N, 1), env_seeds=ENV_SEEDS[:2], gamma=GAMMA)
        with pytest.raises(ValueError, match="NaN"):
            sc.linear("lin", torch.full((M, N, 1), float("nan")), env_seeds=ENV_SEEDS[:2], gamma=GAMMA)
    with pytest.raises(ValueError, match="workers ≤ shards"):
        _toy_collector(1, 2, "local")
    with pytest.raises(ValueError, match="backend='serial' runs one worker"):
        _toy_collector(2, 2, "serial")


# ---------------------------------------------------------------------------- worker processes
@pytest.fixture(scope="module")
def reference():
    """The serial collections with S = 4 (what any number of workers must return)."""
    with _toy_collector(4, 1, "serial") as sc:
        return _linear(sc), _gaussian(sc)


@pytest.fixture(scope="module")
def local_pool():
    before = W.descendants()
    sc = _toy_collector(4, 2, "local")
    yield sc
    sc.close()
    assert not (left := W.wait_for_no_descendants(before)), W.describe(left)


def test_two_worker_processes_return_the_serial_bits(local_pool, reference):
    lin, gauss = _linear(local_pool), _gaussian(local_pool)
    assert len(set(local_pool.worker_pids()) - {os.getpid()}) == 2
    assert_same_batch(lin, reference[0])
    assert_same_batch(gauss, reference[1])


def test_an_exception_in_a_worker_is_raised_here_and_the_worker_lives_on(local_pool, reference):
    pids = local_pool.worker_pids()
    with pytest.raises(ValueError, match=r"theta must have shape \[N, d\]") as info:
        local_pool.linear("lin", W.theta_for(M, N, 2), env_seeds=ENV_SEEDS, gamma=GAMMA)
    assert any("raised in collection worker 0 of 2 ('lin': shards 0..1 of 4, episodes 0..5" in n for n in info.value.__notes__)
    assert local_pool.worker_pids() == pids and local_pool.restarts == 0
    assert_same_batch(_linear(local_pool), reference[0])


@pytest.mark.parametrize("retries", [1, 0])
def test_a_worker_killed_mid_collection_is_replaced_or_the_collection_fails_whole(tmp_path, reference, retries, caplog):
    before = W.descendants()
    make_env = functools.partial(W.blocking_toy, str(tmp_path))
    sc = _toy_collector(4, 2, "local", make_env=make_env, retries=retries)
    try:
        pids = sc.worker_pids()
        killer, killed = W.start_killer(str(tmp_path))
        try:
            if retries:
                with caplog.at_level("WARNING", logger="pgpe_rl.collectors.parallel"):
                    batch = _linear(sc, iteration=7)
            else:
                with pytest.raises(WorkerDiedError, match=r"worker \d \(pid \d+, killed by SIGKILL\) died .* iteration 7; "
                                   r"gave up after 0 retries.*nothing of it entered the replay store"):
                    _linear(sc, iteration=7)
        finally:
            killer.join()
        assert killed and killed[0] in pids
        assert sc.restarts == 1
        if retries:
            assert "retrying with fresh workers (1 of 1)" in caplog.text
            ref = reference[0]
            # the retried iteration is the undisturbed one, bit for bit (same θ, same shard seeds)
            assert_same_tensordict(batch.records.exclude("iteration"), ref.records.exclude("iteration"))
            assert (batch.records["iteration"] == 7).all()
            assert killed[0] not in sc.worker_pids()
    finally:
        sc.close()
    assert not (left := W.wait_for_no_descendants(before)), W.describe(left)


def test_close_finishes_the_workers_when_torchrl_shutdown_raises_cannot_close(monkeypatch):
    """On a loaded machine torchrl's faulty-worker check terminates the other workers and closes
    them 0.1 s later, before they have exited: ``ValueError: Cannot close a process while it is
    still running`` (seen once in the kill test above). Closing must still end every worker."""
    before = W.descendants()
    sc = _toy_collector(2, 2, "local")
    try:
        pids = sc.worker_pids()
        assert len(pids) == 2
        env = sc._start().env

        def shutdown_that_gives_up(*args, **kwargs):
            raise ValueError("Cannot close a process while it is still running. You should first call join() or terminate().")

        monkeypatch.setattr(env, "close", shutdown_that_gives_up)
    finally:
        sc.close()  # must not raise
    assert not (left := W.wait_for_no_descendants(before)), W.describe(left)
