"""Collection by Ray actors on a local Ray instance (``ray.init(num_cpus=2)``): the serial bits,
an actor killed mid-collection. Needs the optional extra ``pgpe_rl[ray]``."""

from __future__ import annotations

import functools
import os

import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed (the optional extra: pip install 'pgpe_rl[ray]')")

from pgpe_rl.collectors import WorkerDiedError  # noqa: E402

from . import _workers as W  # noqa: E402
from .test_collect import assert_same_tensordict  # noqa: E402
from .test_parallel import _gaussian, _linear, _toy_collector, assert_same_batch  # noqa: E402


@pytest.fixture(scope="module")
def reference():
    with _toy_collector(4, 1, "serial") as sc:
        return _linear(sc), _gaussian(sc)


def test_ray_actors_return_the_serial_bits(local_ray, reference):
    """Two actors on ``ray.init(num_cpus=2)``; exceptions come back with the actor named."""
    with _toy_collector(4, 2, "ray") as sc:
        pids = sc.worker_pids()
        assert len(set(pids)) == 2 and os.getpid() not in pids
        assert_same_batch(_linear(sc), reference[0])
        assert_same_batch(_gaussian(sc), reference[1])
        with pytest.raises(ValueError, match=r"theta must have shape \[N, d\]") as info:
            sc.linear("lin", W.theta_for(2, 6, 2), env_seeds=[11, 12, 13, 14], gamma=0.9)
        assert any("a Ray actor" in n for n in info.value.__notes__)
    assert ray.is_initialized()  # a Ray instance the collector did not start stays up


@pytest.mark.parametrize("retries", [1, 0])
def test_an_actor_killed_mid_collection_is_replaced_or_the_collection_fails_whole(local_ray, reference, tmp_path, retries):
    make_env = functools.partial(W.blocking_toy, str(tmp_path))
    with _toy_collector(4, 2, "ray", make_env=make_env, retries=retries) as sc:
        pids = sc.worker_pids()
        killer, killed = W.start_killer(str(tmp_path))
        try:
            if retries:
                batch = _linear(sc, iteration=7)
            else:
                with pytest.raises(WorkerDiedError, match=r"Ray actor of worker \d died.*iteration 7; gave up after 0 retries"):
                    _linear(sc, iteration=7)
        finally:
            killer.join()
        assert killed[0] in pids and sc.restarts == 1
        if retries:
            assert_same_tensordict(batch.records.exclude("iteration"), reference[0].records.exclude("iteration"))
            assert killed[0] not in sc.worker_pids()
