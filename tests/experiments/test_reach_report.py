"""pgpe_rl.experiments.reach_report: the reach statistics of learned mean policies."""

from __future__ import annotations

import csv
from types import SimpleNamespace

import torch
from omegaconf import OmegaConf

from pgpe_rl.envs.humanoid import HumanoidReachEnv, closest_configuration
from pgpe_rl.experiments.reach_report import reach_report
from pgpe_rl.experiments.reaching import MethodRun, compose_train_config


def _reaching_theta() -> torch.Tensor:
    env = HumanoidReachEnv("reach-2dof", 1, dtype=torch.float64)
    posture, _ = closest_configuration(env.model, env.target)
    command = posture.copy()
    for _ in range(3):  # raised against the servos' sag
        th = env.posture_theta(command)
        td = env.rollout(100, lambda td: td.set("action", td["observation"] @ th))
        command = command + (posture - env.qpos_from_observation(td["next", "observation"][0, -1]))
    return env.posture_theta(command).reshape(-1)


def test_a_reaching_policy_counts_and_a_parked_one_does_not(tmp_path):
    tcfg = compose_train_config(["env=reach_2dof", "algo=iw_pgpe_ob"])
    reach = _reaching_theta()
    eta = torch.stack([reach, torch.zeros_like(reach), reach])  # trials 0 and 2 reach, 1 parks 15 cm away
    runs = {"iw_pgpe_ob": MethodRun("iw_pgpe_ob", "IW-PGPE-OB", SimpleNamespace(params={"eta": eta}), 0.0, tcfg)}
    cfg = OmegaConf.create({"reach_radius": 0.05})
    out = reach_report(cfg, str(tmp_path), {"iterations": 7}, runs, "x", "test")  # 7 < 20: only the end
    s = out["IW-PGPE-OB"]["7"]
    assert s["trials"] == 3 and s["reach_within_10_steps"] == 2 and s["reach_at_all"] == 2
    # the parked arm swings through the target on its way to the middle of the ranges: it passes
    # within 5 cm (the looser count) but does not stay (the reach count)
    assert s["pass_within_10_steps"] == 3
    assert s["reach_step_per_trial"][1] is None and all(k <= 10 for k in s["reach_step_per_trial"][::2])
    assert abs(s["fraction_within_10_steps"] - 2 / 3) < 1e-12
    with open(tmp_path / "x_reach.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["trial"] for r in rows] == ["0", "1", "2"]
    assert rows[1]["reach_step"] == "" and 1 <= int(rows[1]["first_step"]) <= 10
    assert 1 <= int(rows[0]["first_step"]) <= int(rows[0]["reach_step"])
    assert 0.1 < float(rows[1]["final_distance"]) < 0.2 and float(rows[0]["final_distance"]) < 0.05
    with open(tmp_path / "x_distance.csv") as f:
        curve = list(csv.DictReader(f))
    assert len(curve) == 100  # one row per step of the one iteration
    # the mean over the trials at the last step
    d = [float(r["final_distance"]) for r in rows]
    assert abs(float(curve[-1]["distance_mean"]) - sum(d) / 3) < 1e-12
    assert (tmp_path / "x_distance.png").stat().st_size > 0
