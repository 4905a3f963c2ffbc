"""IW-PGPE-OB+ (configs/algo/iw_pgpe_ob_plus.yaml) learns mountain car faster than the thesis'
IW-PGPE-OB from the same Θ₀: the short version of benchmarks/peers.py's claim, on other seeds.

Thresholds from the distribution over 20 seeds (7–26) of the two statistics below
(scripts/measure_thresholds.py winning; docs/testing.md): each is the 20-seed mean − 4 SD,
rounded down, and both are above what the claim needs (0: IW-PGPE-OB+ at the goal on more
trials than IW-PGPE-OB)."""

from __future__ import annotations

import pytest

from pgpe_rl.train import train

from ._util import compose_cfg

THRESHOLD = -10.8907  # at the goal from step 25 on (benchmarks/peers.py: MOUNTAIN_CAR_THRESHOLD)
SEED = 7
# fraction of IW-PGPE-OB+'s 16 trials at the goal after 200 episodes: over seeds 7–26 0.63 ± 0.11 (SD;
# min 0.44), IW-PGPE-OB's 0.03 ± 0.04; the difference 0.59 ± 0.12 (min 0.44)
AT_GOAL_MIN = 0.18
ADVANTAGE_MIN = 0.12  # that fraction minus IW-PGPE-OB's


def _run(run_dir: str, algo: str, seed: int):
    # 16 trials × 20 iterations × N = 10: a 200-episode budget; the mean policy is evaluated at the end
    cfg = compose_cfg(f"algo={algo}", "env=mountain_car", f"seed={seed}", "trials=16", "iterations=20",
                      "episodes=10", "eval_episodes=1", "eval_every=20", "logger=none")
    return train(cfg, run_dir=f"{run_dir}/{algo}")


def winning_stats(seed: int, run_dir: str) -> dict[str, float]:
    plus, thesis = _run(run_dir, "iw_pgpe_ob_plus", seed), _run(run_dir, "iw_pgpe_ob", seed)
    assert (plus.mean_policy_return[0] == thesis.mean_policy_return[0]).all()  # the same Θ₀ per trial
    at_goal_plus = (plus.mean_policy_return[-1] >= THRESHOLD).float().mean().item()
    at_goal_thesis = (thesis.mean_policy_return[-1] >= THRESHOLD).float().mean().item()
    return {"at goal IW-PGPE-OB+": at_goal_plus, "at goal IW-PGPE-OB": at_goal_thesis, "advantage": at_goal_plus - at_goal_thesis}


@pytest.mark.statistical
def test_iw_pgpe_ob_plus_beats_the_thesis_iw_pgpe_ob_on_mountain_car(tmp_path):
    s = winning_stats(SEED, str(tmp_path))
    assert s["at goal IW-PGPE-OB+"] >= AT_GOAL_MIN and s["advantage"] >= ADVANTAGE_MIN, s
