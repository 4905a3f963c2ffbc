"""The learned policy in TensorBoard: every ``logger.video_every`` iterations of a reach run or an
``env=gym`` run (and after the last), one episode of trial 0's mean policy as an animated GIF
under ``video/mean_policy`` (:meth:`pgpe_rl.monitoring.RunLogger.log_video`).

On ``env=gym`` the episode is the one :meth:`pgpe_rl.learned.LearnedPolicy.frames` renders
(Gymnasium's ``render_mode="rgb_array"``, the run's normaliser map of trial 0, env seed 0) at
160×160 (a MuJoCo task renders at that size), every k-th step for the smallest k that plays the
task's ``render_fps`` in real time at ≤ 25 frames per second and renders at most
:data:`MAX_GYM_FRAMES` over the horizon (Hopper-v5, 125 fps, T = 1000: every 10th step, 12.5 fps).
A task that cannot render is skipped with a warning; the run goes on.

The mean policy is θ = η (PGPE family) or the Gaussian policy's mean action, θ = M flattened
row-major (REINFORCE family), as the train loop's ``eval/mean_policy_return`` evaluates it. The
episode runs in an env of its own, and the global torch RNG is restored afterwards: a run's
numbers are the same with or without videos (``tests/training/test_tensorboard.py``). The reach tasks
are deterministic by default, so the episode shown is the one the evaluation scored.

Cost, kept small: 160×120 frames of every 2nd control step (51 frames for T = 100), played at
10 fps (real time: the control period is 50 ms). Rendering dominates the cost (MuJoCo's
offscreen renderer, on the CPU with ``MUJOCO_GL=egl`` and no GPU): for T = 100, 3.2 s to render
the 51 frames and 0.03-0.08 s to encode a GIF of 10 kB (2-DoF) to 28 kB (9-DoF), measured once on
a 2-core machine under a load of 4.
"""

from __future__ import annotations

import copy
import warnings
from typing import Any

import numpy as np
import torch

__all__ = ["TAG", "WIDTH", "HEIGHT", "EVERY", "FPS", "video_due", "reach_frames", "mean_policy_frames", "gym_frames", "log_mean_policy_video"]

TAG = "video/mean_policy"
WIDTH, HEIGHT = 160, 120
EVERY = 2  # render every 2nd step: the reach tasks' motion is smooth at 100 ms
FPS = 10  # real time at EVERY = 2 (50 ms control period)
#: env=gym: at most about this many frames per video (rendering costs ~0.06-0.1 s a frame on a
#: 2-core machine without a GPU: Hopper-v5's 1000 steps, every 10th, ~10 s every logger.video_every)
MAX_GYM_FRAMES = 100


def video_due(cfg: Any, step: int) -> bool:
    """Whether iteration ``step`` (1-based) logs a video: ``logger.video_every`` is set,
    TensorBoard is on, the task is a reach task or ``env=gym`` (of the PGPE family, whose runs
    :func:`pgpe_rl.learned.policy_from_state` rebuilds), and ``step`` is a multiple of it or the last."""
    from pgpe_rl.learned import can_render

    k = cfg.logger.video_every
    if k is None or not cfg.logger.tensorboard or not can_render(cfg.env.name):
        return False
    return step % k == 0 or step == cfg.iterations


def _camera(env_name: str) -> str:
    # the recipes' cameras (configs/experiment/fig4_*.yaml): the 2-DoF arm moves in the side view
    return "side" if env_name == "reach_2dof" else "front"


def reach_frames(env_cfg: Any, feature_map: torch.nn.Module, theta: torch.Tensor, policy: Any = None, *,
                 seed: int = 0, horizon: int | None = None) -> np.ndarray:
    """Frames ``[T//EVERY + 1, HEIGHT, WIDTH, 3]`` uint8 of one episode of the deterministic policy
    θ ``[d]`` on the reach task of ``env_cfg`` (initial pose first), the env seeded with ``seed``;
    ``policy``: the θ-policy (``None``: the linear a = Θᵀφ(s)), ``horizon``: T (``env.horizon``)."""
    from pgpe_rl.collectors import collect_linear
    from pgpe_rl.envs.render import episode_qpos, render_frames
    from pgpe_rl.train import build_env

    with torch.random.fork_rng(devices=[]):  # whatever draws the episode makes, not the run's
        env = build_env(env_cfg, 1)
        try:
            env.set_seed(int(seed))
            batch = collect_linear(env, feature_map, theta.reshape(1, 1, -1), horizon=int(horizon or env_cfg.horizon),
                                   gamma=env_cfg.gamma, policy=policy)
            qpos = episode_qpos(env, batch.trajectories[0], episode=0)
            return render_frames(env.model, qpos[::EVERY], width=WIDTH, height=HEIGHT, camera=_camera(str(env_cfg.name)))
        finally:
            env.close()


def mean_policy_frames(run: Any, trial: int = 0) -> np.ndarray:
    """Frames ``[T//EVERY + 1, HEIGHT, WIDTH, 3]`` uint8 of one episode of ``trial``'s mean policy
    of a :class:`pgpe_rl.train._Run` on a reach task (initial pose first): :func:`reach_frames`."""
    if run.family == "pgpe":
        theta, policy = run.params.eta.detach()[trial], copy.deepcopy(run.policy)
    else:  # a = Mᵀφ(s), the linear policy of θ = M row-major (LinearPolicy's layout)
        theta, policy = run.params.mu.detach()[trial].flatten(), None
    return reach_frames(run.cfg.env, run.features, theta, policy, seed=0)


def gym_frames(run: Any, step: int) -> tuple[np.ndarray, float]:
    """Frames ``[L//k + 1, WIDTH, WIDTH, 3]`` uint8 of one episode of trial 0's mean policy of an
    ``env=gym`` :class:`pgpe_rl.train._Run` after iteration ``step``, and the fps that plays them
    in real time."""
    from pgpe_rl.config import to_yaml
    from pgpe_rl.learned import policy_from_state

    state = {"config_yaml": to_yaml(run.cfg), "loss": dict(run.loss.state_dict()), "iteration": step,
             "episode_task": run.episode_task.state_dict()}
    with torch.random.fork_rng(devices=[]):
        policy = policy_from_state(state, 0)
        frames = policy.frames(seed=0, every=None, size=(WIDTH, WIDTH), max_frames=MAX_GYM_FRAMES)
    return frames, (policy.render_fps or 25.0) / policy.frame_stride


def log_mean_policy_video(run: Any, logger: Any, step: int) -> None:
    """After iteration ``step``: the mean policy's video, if :func:`video_due`. Without an
    offscreen OpenGL backend, or on a Gymnasium task that cannot render (no ``rgb_array``, a
    renderer not installed: Pendulum-v1 without pygame), the run goes on without videos, after one
    warning."""
    if not video_due(run.cfg, step) or getattr(run, "videos_failed", False):
        return
    from pgpe_rl.envs.render import RenderError

    gym = str(run.cfg.env.name) == "gym"
    try:
        frames, fps = gym_frames(run, step) if gym else (mean_policy_frames(run), FPS)
    except Exception as err:  # noqa: BLE001 - the video is optional, the run is not
        # a reach task: only MuJoCo's RenderError; a Gymnasium task may fail in its own renderer
        # (no rgb_array, pygame not installed, no GL context), and each is skipped the same way
        if not (gym or isinstance(err, RenderError)):
            raise
        warnings.warn(f"logger.video_every={run.cfg.logger.video_every}: no video of the mean policy ({err}); "
                      "this run logs no more (logger.video_every=null switches the videos off)", RuntimeWarning, stacklevel=2)
        run.videos_failed = True  # one warning per run: what failed once (a renderer not installed) fails again
        return
    logger.log_video(TAG, frames, step, fps=fps)
