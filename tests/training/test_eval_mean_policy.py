"""The evaluation of the mean policy: once per trial on a deterministic task, e times otherwise."""

from __future__ import annotations

import pytest
import torch

from pgpe_rl.collectors import collect_linear
from pgpe_rl.train import _Run, build_env, build_features, train

from ._util import compose_cfg


def _cfg(env, *extra):
    return compose_cfg(f"env={env}", "trials=3", "episodes=3", "iterations=2", "eval_episodes=4",
                       "logger=none", "env.horizon=12", *extra)


@pytest.mark.parametrize(("env", "algo"), [("reach_2dof", "iw_pgpe_ob"), ("mountain_car", "pgpe_ob"),
                                           ("reach_2dof", "iw_reinforce_ob")])
def test_deterministic_task_runs_the_mean_policy_once_and_gets_its_return(tmp_path, env, algo):
    cfg = _cfg(env, f"algo={algo}")
    run = _Run(cfg, str(tmp_path))
    try:
        assert run.mean_episodes == 1
        slots = (cfg.eval_episodes + 1) if run.family == "pgpe" else cfg.eval_episodes
        assert int(run.eval_env.batch_size[0]) == cfg.trials * slots
        _, mean = run.evaluate(0)
        # the return of one episode of θ = η (PGPE) / of the mean action, rolled out here
        if run.family == "pgpe":
            theta = run.params.eta.detach()
        else:
            theta = run.params.mu.detach().flatten(-2)
        env_ = build_env(cfg.env, cfg.trials * 3)  # three copies per trial: all the same episode
        r = collect_linear(env_, build_features(cfg.env, env_), theta.unsqueeze(-2).expand(-1, 3, -1).contiguous(),
                           horizon=cfg.env.horizon, gamma=cfg.env.gamma).returns
        assert torch.equal(r[:, 0], r[:, 1]) and torch.equal(r[:, 0], r[:, 2])  # deterministic
        torch.testing.assert_close(mean, r[:, 0].to(mean.dtype), rtol=1e-12, atol=1e-12)
    finally:
        run.close()


def test_random_task_still_averages_the_mean_policy_over_the_test_episodes(tmp_path):
    cfg = _cfg("toy", "algo=pgpe_ob")
    run = _Run(cfg, str(tmp_path))
    try:
        assert run.mean_episodes == cfg.eval_episodes
        assert int(run.eval_env.batch_size[0]) == cfg.trials * 2 * cfg.eval_episodes
    finally:
        run.close()


def test_a_noisy_reach_start_is_not_deterministic():
    from pgpe_rl.envs import HumanoidReachEnv

    assert HumanoidReachEnv("reach-2dof", 1).deterministic
    assert not HumanoidReachEnv("reach-2dof", 1, init_noise=0.01).deterministic


def test_training_with_the_short_evaluation_still_learns_the_same_bits_twice(tmp_path):
    a = train(_cfg("reach_2dof", "algo=iw_pgpe_ob"), str(tmp_path / "a"))
    b = train(_cfg("reach_2dof", "algo=iw_pgpe_ob"), str(tmp_path / "b"))
    assert torch.equal(a.mean_policy_return, b.mean_policy_return) and torch.equal(a.params["eta"], b.params["eta"])
