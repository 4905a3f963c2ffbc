"""IW-PGPE-OB+ (configs/algo/iw_pgpe_ob_plus.yaml) learns mountain car faster than the thesis'
IW-PGPE-OB from the same Θ₀: the short version of benchmarks/peers.py's claim, on other seeds."""

from __future__ import annotations

from pgpe_rl.train import train

from ._util import compose_cfg

THRESHOLD = -10.8907  # at the goal from step 25 on (benchmarks/peers.py: MOUNTAIN_CAR_THRESHOLD)


def _run(tmp_path, algo: str):
    # 16 trials × 20 iterations × N = 10: a 200-episode budget; the mean policy is evaluated at the end
    cfg = compose_cfg(f"algo={algo}", "env=mountain_car", "seed=7", "trials=16", "iterations=20",
                      "episodes=10", "eval_episodes=1", "eval_every=20", "logger=none")
    return train(cfg, run_dir=str(tmp_path / algo))


def test_iw_pgpe_ob_plus_beats_the_thesis_iw_pgpe_ob_on_mountain_car(tmp_path):
    plus, thesis = _run(tmp_path, "iw_pgpe_ob_plus"), _run(tmp_path, "iw_pgpe_ob")
    assert (plus.mean_policy_return[0] == thesis.mean_policy_return[0]).all()  # the same Θ₀ per trial
    at_goal_plus = (plus.mean_policy_return[-1] >= THRESHOLD).float().mean()
    at_goal_thesis = (thesis.mean_policy_return[-1] >= THRESHOLD).float().mean()
    # measured (with restarts): seed 7 (this test) 0.50 vs 0.00 of the trials at the goal; seeds 8,
    # 9: 0.81 vs 0.06, 0.56 vs 0.00. benchmarks/peers.py has the full protocol (40 seeds, 1000 episodes, the peers)
    assert at_goal_plus >= 0.4 and at_goal_plus >= at_goal_thesis + 0.3, (float(at_goal_plus), float(at_goal_thesis))
