"""Make a filmstrip (and optionally frames and traces) of one reaching episode.

    MUJOCO_GL=egl python scripts/make_filmstrip.py \
        --task reach-2dof --out docs/figures/reach2dof_filmstrip.png

The policy is hand-designed, not learned: the linear policy a = Θᵀs of
``HumanoidReachEnv.posture_theta`` whose closed loop holds the posture that brings the hand to the
target (found by ``closest_configuration``), with that posture corrected three times for the
servos' gravity sag (each time by the error of the posture the previous Θ settled at).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from pgpe_rl.envs.humanoid import TASKS, HumanoidReachEnv, closest_configuration  # noqa: E402
from pgpe_rl.envs.render import (  # noqa: E402
    episode_qpos,
    plot_traces,
    render_frames,
    save_filmstrip,
    save_frames,
    trajectory_traces,
)


def reaching_theta(env: HumanoidReachEnv, corrections: int = 3) -> torch.Tensor:
    """Θ of a linear policy that reaches the target (see the module docstring)."""
    best, _ = closest_configuration(env.model, env.target)
    goal = best[[env.model.joint(name).qposadr[0] for name in env.task.joints]]
    command = goal.copy()
    for _ in range(corrections):
        theta = env.posture_theta(command)
        td = env.rollout(100, lambda td: td.set("action", td["observation"] @ theta))
        reached = td["next", "observation"][0, -1, : len(goal)].double().numpy() / env.observation_scale[: len(goal)]
        command = command + (goal - reached)
    return env.posture_theta(command)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="reach-2dof", choices=sorted(TASKS))
    parser.add_argument("--out", type=Path, default=Path("docs/figures/reach2dof_filmstrip.png"))
    parser.add_argument("--steps", type=int, nargs="+", default=[0, 1, 2, 3, 4, 6, 10, 30])
    parser.add_argument("--width", type=int, default=200)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--camera", default="side", choices=["side", "front"])
    parser.add_argument("--frames-dir", type=Path, default=None, help="also write every frame here")
    parser.add_argument("--traces", type=Path, default=None, help="also write Fig 4.10 traces here")
    args = parser.parse_args()

    env = HumanoidReachEnv(args.task, 1, dtype=torch.float64)
    theta = reaching_theta(env)
    T = max(100, max(args.steps))
    td = env.rollout(T, lambda td: td.set("action", td["observation"] @ theta))
    distance, cost = trajectory_traces(td, episode=0)
    print(f"{args.task}: hand-target distance of steps 1..10 [m]: {np.round(distance[:10], 3)}")
    print(f"control cost of steps 1..10: {np.round(cost[:10])}")
    print(f"final distance {distance[-1]:.3f} m")

    qpos = episode_qpos(env, td)
    size = dict(width=args.width, height=args.height)
    frames = render_frames(env.model, qpos, camera=args.camera, **size)
    path = save_filmstrip(
        args.out, frames, args.steps, title=f"{args.task}: hand-designed linear policy a = Θᵀs"
    )
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} kB)")
    if args.frames_dir is not None:
        print(f"wrote {len(save_frames(frames, args.frames_dir))} frames to {args.frames_dir}")
    if args.traces is not None:
        initial = env.rollout(T, lambda td: td.set("action", env.action_spec.zero()))
        fig = plot_traces(
            {"Θ = 0": trajectory_traces(initial, 0), "hand-designed Θ": (distance, cost)}
        )
        fig.savefig(args.traces)
        print(f"wrote {args.traces}")


if __name__ == "__main__":
    main()
