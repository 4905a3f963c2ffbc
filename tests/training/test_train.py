"""The training loop: it learns, it is deterministic, every method runs, any TorchRL env trains."""

from __future__ import annotations

import csv
import os

import pytest
import torch

from pgpe_rl.checkpoint import latest_checkpoint
from pgpe_rl.monitoring import TAGS as MONITORING_TAGS
from pgpe_rl.train import train

from ._util import REPO, compose_cfg, tb_tag_counts

ALGOS = sorted(f[:-5] for f in os.listdir(os.path.join(REPO, "configs", "algo")) if f.endswith(".yaml"))


def test_default_config_shortened_improves_mountain_car(tmp_path):
    """The main job (IW-PGPE-OB, mountain car, N = 10) over 40 instead of 100 iterations."""
    cfg = compose_cfg("trials=4", "iterations=40", "eval_episodes=20", "eval_every=40", "logger=none")
    res = train(cfg, run_dir=str(tmp_path))
    first, last = res.expected_return[0].mean(), res.expected_return[-1].mean()
    assert last > first + 0.2, (first, last)
    assert res.mean_policy_return[-1].mean() > res.mean_policy_return[0].mean() + 1.0


def test_default_config_shortened_improves_the_toy_task(tmp_path):
    cfg = compose_cfg("env=toy", "trials=4", "iterations=20", "eval_episodes=50", "eval_every=20", "logger=none")
    res = train(cfg, run_dir=str(tmp_path))
    assert (res.expected_return[-1] > res.expected_return[0] + 1.0).all(), res.expected_return


def _short(*extra):
    return compose_cfg("trials=3", "iterations=6", "eval_episodes=10", *extra)


def test_seeded_runs_are_bit_identical_and_seeds_differ(tmp_path):
    runs = [train(_short(f"seed={s}", "logger.progress=false", "logger.plot=false"), run_dir=str(tmp_path / f"{i}")) for i, s in enumerate((0, 0, 1))]
    a, b, c = runs
    for k in a.params:
        assert torch.equal(a.params[k], b.params[k]) and not torch.equal(a.params[k], c.params[k])
    assert torch.equal(a.expected_return, b.expected_return) and torch.equal(a.mean_policy_return, b.mean_policy_return)
    ha = latest_checkpoint(str(tmp_path / "0"))["history"]
    hb = latest_checkpoint(str(tmp_path / "1"))["history"]
    assert ha == hb  # every logged scalar, bit for bit
    with open(tmp_path / "0" / "scalars.csv") as f1, open(tmp_path / "1" / "scalars.csv") as f2:
        assert f1.read() == f2.read()


def test_run_directory_holds_logs_plot_and_checkpoints(tmp_path):
    train(_short("logger.progress=false"), run_dir=str(tmp_path))
    assert (tmp_path / "learning_curve.png").stat().st_size > 1000
    assert (tmp_path / "config.yaml").exists()
    counts = tb_tag_counts(str(tmp_path / "tb"))
    assert counts["_hparams_/session_start_info"] == 1
    assert {t for t in counts if not t.startswith("_hparams_")} == set(MONITORING_TAGS)
    assert counts["eval/expected_return"] == 7 and counts["diag/ess"] == 6
    with open(tmp_path / "scalars.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["tag"] for r in rows} == set(MONITORING_TAGS)
    ckpt = latest_checkpoint(str(tmp_path))
    assert ckpt["iteration"] == 6 and "algo:" in ckpt["config_yaml"]
    # weights_only: the config is YAML text and the RNG state a tensor
    assert isinstance(ckpt["config_yaml"], str) and isinstance(ckpt["rng"]["torch"], torch.Tensor)


@pytest.mark.parametrize("algo", ALGOS)
def test_every_method_config_trains(tmp_path, algo):
    cfg = compose_cfg(f"algo={algo}", "env=toy", "trials=2", "episodes=4", "iterations=3", "eval_episodes=4", "logger=none")
    res = train(cfg, run_dir=str(tmp_path))
    assert res.expected_return.shape == (4, 2) and torch.isfinite(res.expected_return).all()
    moved = [not torch.equal(v, v0) for v, v0 in zip(res.params.values(), _initial_params(cfg, tmp_path))]
    assert any(moved), algo


def _initial_params(cfg, tmp_path):
    from pgpe_rl.train import _Run

    return [v.detach() for _, v in _Run(cfg, str(tmp_path / "fresh")).params.named_parameters()]


def test_mlp_policy_trains(tmp_path):
    cfg = compose_cfg("policy.kind=mlp", "policy.hidden=[4]", "trials=2", "iterations=3", "eval_episodes=4", "logger=none")
    res = train(cfg, run_dir=str(tmp_path))
    assert res.params["eta"].shape == (2, 12 * 4 + 4 + 4 * 1 + 1)
    assert torch.isfinite(res.expected_return).all()
    # a trial of mountain car whose episodes all fail alike has a zero gradient and stays
    _assert_moved(res, _initial_params(cfg, tmp_path), every_trial=False)


def _assert_moved(res, initial, every_trial=True):
    """ρ left its start, in every trial or in one (session 41's audit: these runs passed with no
    step taken)."""
    moved = (res.params["eta"] != initial[0]).any(-1)
    assert bool(moved.all() if every_trial else moved.any()), (res.params["eta"], initial[0])


def test_gymnasium_env_through_torchrl_collector(tmp_path):
    """End-to-end on Pendulum-v1 (continuous actions) through TorchRL's Collector
    (``EpisodeCollector``; ``tests/training/test_gym_runs.py`` has the tasks that end early)."""
    # no videos: Pendulum renders through pygame, which the test extra does not install (its
    # warning is tests/training/test_tensorboard.py's)
    cfg = compose_cfg("env=gym_pendulum", "env.horizon=20", "trials=2", "episodes=4", "iterations=3", "eval_episodes=2",
                      "logger.progress=false", "logger.video_every=null")
    res = train(cfg, run_dir=str(tmp_path))
    assert res.params["eta"].shape == (2, 3)  # linear policy on the 3-D observation
    assert torch.isfinite(res.expected_return).all() and res.expected_return.shape == (4, 2)
    _assert_moved(res, _initial_params(cfg, tmp_path))
    assert (tmp_path / "learning_curve.png").exists()


def test_nan_from_the_env_stops_before_any_update(tmp_path, monkeypatch):
    from pgpe_rl.collectors import NonFiniteRolloutError
    from pgpe_rl.envs import ToyEnv

    original = ToyEnv._transition

    def poisoned(self, state, action):
        nxt, r = original(self, state, action)
        if self.num_envs == 2 * 4 and getattr(self, "_calls", 0) == 3:
            r = r.clone()
            r[5] = float("nan")
        self._calls = getattr(self, "_calls", 0) + 1
        return nxt, r

    monkeypatch.setattr(ToyEnv, "_transition", poisoned)
    cfg = compose_cfg("env=toy", "trials=2", "episodes=4", "iterations=3", "eval_episodes=3", "logger=none")
    with pytest.raises(NonFiniteRolloutError, match=r"episode 5 \(index \[1, 1\].*at step 3 of 10, iteration 0; last action"):
        train(cfg, run_dir=str(tmp_path))
    ckpt = latest_checkpoint(str(tmp_path))
    assert ckpt["iteration"] == 0 and ckpt["store"]["groups"] == []  # nothing entered the store


@pytest.mark.parametrize("algo", ["tiw_enac", "r3"])
def test_comparators_resume_bit_identical(tmp_path, algo):
    """A natural-gradient and an EM method (no optimizer state) through checkpoint and resume:
    drop the last checkpoint of a finished run, resume, and the final policy is the same."""
    import glob

    cfg = compose_cfg(f"algo={algo}", "env=toy", "trials=2", "episodes=4", "iterations=4", "eval_episodes=4", "logger=none")
    ref = train(cfg, run_dir=str(tmp_path))
    last = sorted(glob.glob(str(tmp_path / "checkpoints" / "ckpt_*.pt")))[-1]
    os.unlink(last)
    assert latest_checkpoint(str(tmp_path))["iteration"] == 3
    res = train(compose_cfg(f"resume={tmp_path}"))
    for k in ref.params:
        assert torch.equal(ref.params[k], res.params[k]), k
    assert torch.equal(ref.expected_return, res.expected_return)


@pytest.mark.parametrize("algo", ["iw_pgpe_ob", "iw_reinforce_ob"])
def test_store_without_trajectories_or_memory_mapped_gives_the_same_rho(tmp_path, algo):
    """store.keep_trajectories=false drops the PGPE records' trajectory (no loss reads it) and
    store.memmap_dir keeps the records in files there: neither changes a bit of ρ."""
    from pgpe_rl.train import _Run

    args = (f"algo={algo}", "env=toy", "trials=2", "episodes=4", "iterations=3", "eval_episodes=2", "logger=none")
    ref = train(compose_cfg(*args), run_dir=str(tmp_path / "ref"))
    lean = train(compose_cfg(*args, "store.keep_trajectories=false"), run_dir=str(tmp_path / "lean"))
    mapped = train(compose_cfg(*args, f"store.memmap_dir={tmp_path / 'mm'}"), run_dir=str(tmp_path / "mapped"))
    for k in ref.params:
        assert torch.equal(ref.params[k], lean.params[k]) and torch.equal(ref.params[k], mapped.params[k]), k
    assert os.listdir(tmp_path / "mm")  # the records went to files there
    run = _Run(compose_cfg(*args, "store.keep_trajectories=false"), str(tmp_path / "probe"))
    run.iterate(0)
    assert "trajectory" not in run.store.read().keys()
    if algo == "iw_pgpe_ob":
        full = _Run(compose_cfg(*args), str(tmp_path / "probe_full"))
        full.iterate(0)
        assert "trajectory" in full.store.read().keys()  # the PGPE records carry it by default


def test_lr_decay_and_a_separate_tau_step_survive_a_resume(tmp_path):
    """algo.optim.lr_decay multiplies every optimizer's step size after each iteration and
    algo.optim.tau_lr steps τ with its own SGD; both are in the checkpoint, so a resumed run ends
    on the uninterrupted run's ρ."""
    import glob

    from pgpe_rl.train import _Run

    args = ("algo=pgpe_ob", "env=toy", "trials=2", "episodes=4", "iterations=4", "eval_episodes=2", "logger=none",
            "algo.optim.kind=sgd", "algo.optim.lr=0.1", "algo.optim.lr_decay=0.5", "algo.optim.tau_lr=0.05")
    run = _Run(compose_cfg(*args), str(tmp_path / "probe"))
    tau = run.params.tau.detach().clone()
    for it in range(3):
        run.iterate(it)
    main, scale = run.opts
    assert main.param_groups[0]["params"] == [run.params.eta] and scale.param_groups[0]["params"] == [run.params.tau]
    assert main.param_groups[0]["lr"] == 0.1 * 0.5**3 and scale.param_groups[0]["lr"] == 0.05 * 0.5**3
    assert not torch.equal(run.params.tau.detach(), tau)

    ref = train(compose_cfg(*args), run_dir=str(tmp_path / "ref"))
    os.unlink(sorted(glob.glob(str(tmp_path / "ref" / "checkpoints" / "ckpt_*.pt")))[-1])
    res = train(compose_cfg(f"resume={tmp_path / 'ref'}"))
    for k in ref.params:
        assert torch.equal(ref.params[k], res.params[k]), k
