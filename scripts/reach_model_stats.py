"""The measurements behind the reach models (docs/reaching.md): for each task and model, over
Θ ~ N(0, I) (the thesis' start), how often commanded targets fall beyond a joint limit, joints end
at a limit, steps hit the cost cap, and k₂ × cost term ÷ distance term; then the discounted
returns of a hand-designed reach, of Θ = 0 and of the mean over Θ ~ N(0, I).

    MUJOCO_GL=egl python scripts/reach_model_stats.py            # 512 draws, about 30 s
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from pgpe_rl.envs.humanoid import COST_CAP, DISTANCE_SCALE, MODELS, TASKS, HumanoidReachEnv  # noqa: E402

T, GAMMA = 100, 0.9


def random_policy_stats(task: str, model: str, draws: int, seed: int) -> dict[str, float]:
    env = HumanoidReachEnv(task, draws, dtype=torch.float64, model=model)
    k = len(env.task.joints)
    theta = torch.randn(draws, 2 * k, k, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    td = env.rollout_linear(theta, T)
    cost = td["next", "control_cost"][..., 0].numpy()
    dist = td["next", "distance"][..., 0].numpy()
    q = env.qpos_from_observation(td["next", "observation"][:, -1])[:, env._qadr]
    target = td["action"].numpy() + env.action_origin
    disc = GAMMA ** np.arange(T)
    d_term = (np.exp(-DISTANCE_SCALE * dist) * disc).sum(1).mean()
    c_term = env.cost_weight * (np.minimum(cost, COST_CAP) * disc).sum(1).mean()
    return {
        "cost / distance term": c_term / d_term,
        "targets beyond a limit": float(((target < env.joint_low) | (target > env.joint_high)).mean()),
        "joints at a limit at T": float(((q < env.joint_low + 0.02) | (q > env.joint_high - 0.02)).mean()),
        "steps at the cost cap": float((cost >= COST_CAP).mean()),
        "mean return": float((td["next", "reward"][..., 0].numpy() * disc).sum(1).mean()),
    }


def policy_return(env: HumanoidReachEnv, theta: torch.Tensor) -> float:
    td = env.rollout(T, lambda td: td.set("action", td["observation"] @ theta))
    return float((td["next", "reward"][0, :, 0].numpy() * GAMMA ** np.arange(T)).sum())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--draws", type=int, default=512)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    from make_filmstrip import reaching_theta

    for task in TASKS:
        for model in MODELS:
            s = random_policy_stats(task, model, a.draws, a.seed)
            env = HumanoidReachEnv(task, 1, dtype=torch.float64, model=model)
            k = len(env.task.joints)
            reach = policy_return(env, reaching_theta(env))
            zero = policy_return(env, torch.zeros(2 * k, k, dtype=torch.float64))
            print(f"{task} {model:9s} " + "  ".join(f"{n} {v:.3g}" for n, v in s.items())
                  + f"  | reach {reach:.2f}  Θ=0 {zero:.2f}", flush=True)


if __name__ == "__main__":
    main()
