"""The learned policy of a run, to act with after training: ``load_policy(run_dir)``.

A run of the PGPE family ends with a hyper-policy ρ = (η, τ) per trial; the policy it learned is
the mean policy θ = η (what ``eval/mean_policy_return`` scores). :func:`load_policy` rebuilds it
from the run directory's newest checkpoint (or a checkpoint file) exactly as the run applied it:
the same feature map φ, the same θ-policy (linear or MLP), the observation normaliser's map of
that checkpoint (``env.normalize_obs``), and the clip to the action bounds (``env.clip_actions``)::

    from pgpe_rl.learned import load_policy
    policy = load_policy("outputs/2026-12-24/09-00-00_IW-PGPE-OB+_gym", trial=0)   # pgpe-train algo=iw_pgpe_ob_plus env=gym ...
    action = policy(observation)            # numpy in, numpy out; torch in, torch out; [o] or [B, o]
    returns = policy.evaluate(episodes=10, seed=123)      # fresh episodes of the run's env
    policy.save_animation("hopper.gif", seed=0)            # env=gym or a reach task: one episode, rendered

A run of the REINFORCE family ends with a Gaussian policy N(Mᵀφ(s), σ²) per trial; its learned
policy is the mean action a = Mᵀφ(s), the linear policy of θ = M row-major (what that family's
``eval/mean_policy_return`` scores).
"""

from __future__ import annotations

import copy
import math
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pgpe_rl.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint
from pgpe_rl.estimators._checks import check_finite

__all__ = ["LearnedPolicy", "can_render", "load_policy", "policy_from_state", "main"]


def _check_seed(seed: Any) -> int:
    """An evaluation's ``seed``: an int in [0, 2**32) (the collectors' and Gymnasium's range; before,
    -1 failed inside torchrl without naming it, 1.5 was cut to 1 and 2**40 accepted)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < 2**32:
        raise ValueError(f"seed must be an int in [0, 2**32); got {seed!r}")
    return int(seed)


def _check_horizon(horizon: Any, default: int) -> int:
    """An evaluation's ``horizon``: None (the run's ``env.horizon``) or a positive int (before, 0 ran
    the run's horizon without a word)."""
    if horizon is None:
        return int(default)
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise ValueError(f"horizon must be a positive int or None (the run's env.horizon = {default}); got {horizon!r}")
    return int(horizon)


class LearnedPolicy:
    """Trial ``trial``'s mean policy θ = η of a run (module docstring).

    Attributes:
        cfg: the run's config.
        theta: θ ``[d]``.
        policy: the :class:`pgpe_rl.policies.EpisodePolicy` of one episode that applies it
            (observation cast, normalised, a = policy(θ, φ(s̃)), clipped, cast to the action dtype).
        iteration: the checkpoint's iteration.
        trials: the run's number of trials.
        obs_dim: o, the observation's length.
    """

    def __init__(self, cfg, theta: torch.Tensor, policy, iteration: int, trials: int = 1,
                 obs_dim: int | None = None) -> None:
        self.cfg, self.theta, self.policy, self.iteration, self.trials = cfg, theta, policy, iteration, trials
        self.obs_dim = obs_dim
        self.render_fps: float | None = None  # the Gymnasium task's render_fps, once frames() has built it
        self.frame_stride = 1  # the steps between two of frames()'s frames

    @torch.no_grad()
    def __call__(self, observation):
        """The action for ``observation`` ``[o]`` or ``[B, o]`` (numpy or torch, any float dtype)."""
        is_numpy = not isinstance(observation, torch.Tensor)
        obs = torch.as_tensor(np.asarray(observation) if is_numpy else observation)
        single = obs.ndim == 1
        rows = obs.reshape(1, -1) if single else obs
        if rows.ndim != 2 or (self.obs_dim is not None and rows.shape[-1] != self.obs_dim):
            raise ValueError(f"observation must be [o] or [B, o] with o = {self.obs_dim}; got {tuple(obs.shape)}")
        if rows.is_floating_point():  # a linear policy would act on a NaN or ±inf with one
            check_finite("observation [row, coordinate]", rows)
        index = torch.zeros(rows.shape[0], dtype=torch.int64)  # every row is the one episode's
        action = self.policy.act(rows, index)["action"]
        action = action[0] if single else action
        return action.numpy() if is_numpy else action

    @torch.no_grad()
    def evaluate(self, episodes: int = 10, seed: int = 0, horizon: int | None = None) -> torch.Tensor:
        """The returns ``[episodes]`` of fresh episodes of the run's env (``env.gamma``-discounted,
        as the run scored them), each up to its end or ``horizon`` (default ``env.horizon``)."""
        from pgpe_rl.collectors import EpisodeCollector
        from pgpe_rl.policies import EpisodePolicy
        from pgpe_rl.train import build_env

        if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
            raise ValueError(f"episodes must be a positive int; got {episodes!r}")
        seed, horizon = _check_seed(seed), _check_horizon(horizon, self.cfg.env.horizon)
        env = build_env(self.cfg.env, episodes)
        env.set_seed(seed)
        p = self.policy
        bounds = {"action_low": p.action_low, "action_high": p.action_high} if p.clip else {}
        many = EpisodePolicy(p.policy, episodes, dtype=p.dtype, normalizer=p.normalizer,
                             action_dtype=p.action_dtype, **bounds)
        try:
            with EpisodeCollector(env, many, horizon=horizon) as collector:
                theta = self.theta.expand(episodes, -1)
                return collector.collect(theta, gamma=float(self.cfg.env.gamma), update_normalizer=False).returns
        finally:
            if not env.is_closed:
                env.close()

    def frames(self, seed: int = 0, horizon: int | None = None, *, every: int | None = 1,
               size: tuple[int, int] | None = None, max_frames: int | None = None) -> np.ndarray:
        """One episode on ``gymnasium.make(env.id, render_mode="rgb_array")``, built as the run's
        slots are (:func:`pgpe_rl.envs.make_gym_env`'s ``env.kwargs``, time limit and flattened
        observation): its frames ``[L + 1, H, W, 3]`` uint8, the reset's first. ``every``: render
        only every ``every``-th step (the first and the last always; ``None``: the stride that
        plays the task's ``render_fps`` at ≤ 25 frames per second and, with ``max_frames``,
        renders at most about that many over the horizon; kept in ``frame_stride``);
        ``size``: ``(W, H)`` (a MuJoCo task renders at it, another is resized to it). A reach task: as the recipes' films
        (:func:`pgpe_rl.trainers.video.reach_frames`; ``every`` and ``size`` are theirs)."""
        from pgpe_rl.config import env_kwargs
        from pgpe_rl.envs.gym import _make_one, is_mujoco_task

        e = self.cfg.env
        seed = _check_seed(seed)
        horizon = None if horizon is None else _check_horizon(horizon, e.horizon)
        if str(e.name).startswith("reach_"):  # the thesis' humanoid: MuJoCo's offscreen renderer
            from pgpe_rl.trainers.video import reach_frames

            inner = self.policy.policy
            return reach_frames(e, inner.feature_map, self.theta, copy.deepcopy(inner), seed=seed, horizon=horizon)
        if not can_render(e.name):
            raise ValueError(f"frames and save_animation render env=gym and the reach tasks; this run's env.name is {str(e.name)!r}")
        if every is not None and (isinstance(every, bool) or not isinstance(every, int) or every < 1):
            raise ValueError(f"every must be a positive int or None; got {every!r}")
        steps = {} if e.max_episode_steps is None else {"max_episode_steps": e.max_episode_steps}
        where = f"env.id={str(e.id)!r} cannot be rendered"
        kwargs = {"render_mode": "rgb_array", **steps, **env_kwargs(e)}
        if size is not None and is_mujoco_task(e.id):  # MujocoEnv renders at width × height
            kwargs.setdefault("width", int(size[0]))
            kwargs.setdefault("height", int(size[1]))
        try:
            with warnings.catch_warnings():  # a task not listing rgb_array may still render; frame() checks
                warnings.filterwarnings("ignore", message=".*not in the possible render_modes")
                env = _make_one(e.id, "env.id", kwargs)
        except TypeError as err:  # an env whose __init__ takes no render_mode
            raise ValueError(f"{where}: gymnasium.make(..., render_mode='rgb_array') raised TypeError: {err}") from err

        from gymnasium.error import DependencyNotInstalled

        def frame() -> np.ndarray:
            try:
                image = env.render()
            except (DependencyNotInstalled, ImportError) as err:  # Pendulum-v1 without pygame, ...
                raise ValueError(f"{where}: its render() needs a package that is not installed: {err}") from err
            shape = getattr(image, "shape", None)
            if shape is None or len(shape) != 3 or shape[-1] != 3:
                modes = env.metadata.get("render_modes", [])
                raise ValueError(f"{where}: its render() returned {type(image).__name__} "
                                 f"{'' if shape is None else tuple(shape)}, not an RGB image [H, W, 3] "
                                 f"(the task's render_modes: {modes})")
            return _resized(np.asarray(image, dtype=np.uint8), size)

        fps = env.metadata.get("render_fps")  # a MuJoCo task sets it from its time step when built
        self.render_fps = float(fps) if fps else None
        if every is None:  # real time at ≤ 25 frames per second (Hopper's 125 fps: every 5th step)
            every = max(1, math.ceil((self.render_fps or 25.0) / 25.0))
            if max_frames:
                every = max(every, math.ceil(int(horizon or e.horizon) / int(max_frames)))
        self.frame_stride = every
        try:
            obs, _ = env.reset(seed=int(seed))
            out = [frame()]
            for t in range(1, int(horizon or e.horizon) + 1):
                obs, _, terminated, truncated, _ = env.step(self(np.asarray(obs, dtype=np.float64)))
                end = terminated or truncated or t == int(horizon or e.horizon)
                if t % every == 0 or end:
                    out.append(frame())
                if terminated or truncated:
                    break
        finally:
            env.close()
        return np.stack(out).astype(np.uint8)

    def save_animation(self, path: str | os.PathLike, seed: int = 0, *, fps: float | None = None,
                       every: int = 1, horizon: int | None = None, size: tuple[int, int] | None = None) -> Path:
        """:meth:`frames` as an animated GIF at ``path``, every ``every``-th frame, played in real
        time by default (``fps``: the task's ``render_fps``, else 30), resized to ``size`` (W, H) if given."""
        from pgpe_rl.envs.render import MAX_GIF_FPS, check_gif_path, save_animation

        check_gif_path(path)  # before the episode is rendered
        frames = self.frames(seed, horizon)
        if fps is None and str(self.cfg.env.name).startswith("reach_"):
            from pgpe_rl.trainers.video import FPS

            fps = float(FPS)  # real time: every 2nd 50 ms step is a frame
        elif fps is None:
            fps = self.render_fps or 30.0  # the task's own, as frames() found it
            if fps / every > MAX_GIF_FPS:  # a GIF plays at most MAX_GIF_FPS: skip frames, keep real time
                every = math.ceil(fps / MAX_GIF_FPS)
        return save_animation(frames, path, fps=fps / every, every=every, size=size)


def can_render(env_name: str) -> bool:
    """Whether :meth:`LearnedPolicy.frames` renders a run of ``env.name``: an ``env=gym`` task
    (Gymnasium's ``rgb_array``) or a reach task (MuJoCo's offscreen renderer)."""
    name = str(env_name)
    return name == "gym" or name.startswith("reach_")


def _resized(image: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    if size is None or (image.shape[1], image.shape[0]) == tuple(size):
        return image
    from PIL import Image

    return np.asarray(Image.fromarray(image).resize(tuple(int(v) for v in size), Image.Resampling.LANCZOS))


def load_policy(run: str | os.PathLike, trial: int = 0) -> LearnedPolicy:
    """Trial ``trial``'s mean policy from ``run``: a run directory (its newest checkpoint; a recipe's
    method run without checkpoints: its ``params.pt``) or a checkpoint file
    (``<run>/checkpoints/ckpt_*.pt``)."""
    run = os.fspath(run)
    if os.path.isdir(run):
        state = latest_checkpoint(run)
        if state is None:
            state = _recipe_run_state(run)
        if state is None:
            raise FileNotFoundError(f"{run!r}: no checkpoint in {os.path.join(run, 'checkpoints')}"
                                    + ("" if os.path.isdir(os.path.join(run, "checkpoints")) or not os.path.isdir(os.path.join(run, "runs"))
                                       else f" (a recipe's output: its methods' runs are {os.path.join(run, 'runs', '<method>')})"))
    elif os.path.isfile(run):
        state = load_checkpoint(run)
    else:
        raise FileNotFoundError(f"{run!r} is neither a run directory nor a checkpoint file")
    return policy_from_state(state, trial)


def _recipe_run_state(run: str) -> dict[str, Any] | None:
    """A recipe's method run without checkpoints (the reach recipes delete them unless
    ``keep_checkpoints=true``) as the part of a checkpoint state :func:`policy_from_state` reads:
    its ``config.yaml`` and the final parameters the recipe saved in ``params.pt``. Before session
    44 ``pgpe-eval`` refused these, the runs a user most wants a GIF of (an outside probe). None
    where the directory has neither; a run whose policy needs its observation map (kept only in
    checkpoints) is refused."""
    params_path, config_path = os.path.join(run, "params.pt"), os.path.join(run, "config.yaml")
    if not (os.path.isfile(params_path) and os.path.isfile(config_path)):
        return None
    from pgpe_rl.config import from_yaml

    with open(config_path) as f:
        config_yaml = f.read()
    cfg = from_yaml(config_yaml)
    if cfg.env.get("normalize_obs"):
        raise FileNotFoundError(f"{run!r}: no checkpoint, and its params.pt lacks the observation map its policy was learned "
                                "under (env.normalize_obs=true); rerun it keeping its checkpoints (keep_checkpoints=true)")
    params = torch.load(params_path, map_location="cpu", weights_only=True)
    loss = {"hyper_policy.eta": params["eta"]} if "eta" in params else {"policy.mu": params["mu"]}
    return {"config_yaml": config_yaml, "loss": loss, "iteration": int(cfg.iterations), "episode_task": {}}


def policy_from_state(state: dict[str, Any], trial: int = 0) -> LearnedPolicy:
    """Trial ``trial``'s mean policy from a checkpoint's ``state`` (:func:`load_policy`), of which
    it reads ``config_yaml``, ``loss``, ``episode_task`` (the normaliser) and ``iteration``."""
    from pgpe_rl.collectors import episode_policy
    from pgpe_rl.collectors.torchrl_collect import _observation_dim
    from pgpe_rl.config import EPISODE_TASKS, from_yaml
    from pgpe_rl.envs import ObservationNormalizer
    from pgpe_rl.train import _worker_policy, build_env, build_features

    cfg = from_yaml(state["config_yaml"])
    if cfg.algo.family == "pgpe":
        eta = state["loss"]["hyper_policy.eta"]
    else:  # the Gaussian policy's mean action a = Mᵀφ(s): θ = M row-major, as eval/mean_policy scores it
        eta = state["loss"]["policy.mu"].flatten(-2)
    if isinstance(trial, bool) or not isinstance(trial, int) or not 0 <= trial < eta.shape[0]:
        raise ValueError(f"trial must be an int in [0, {eta.shape[0]}) (the run's trials); got {trial!r}")
    env = build_env(cfg.env, 1)
    try:
        obs_dim = _observation_dim(env)
        features = build_features(cfg.env, env)
        k = int(env.full_action_spec["action"].shape[-1])
        inner = _worker_policy(cfg.policy, features, k)
        normalizer = None
        saved = state.get("episode_task", {}).get("normalizer")
        if saved is not None:  # the checkpoint's map, trial ``trial``'s row
            full = ObservationNormalizer(int(saved["loc"].shape[-1]), trials=int(saved["loc"].shape[0]))
            full.load_state_dict(saved)
            normalizer = ObservationNormalizer(full.obs_dim, trials=1, min_var=full.min_var, clip=full.clip)
            normalizer.load_state_dict({key: value[trial : trial + 1] for key, value in full.state_dict().items()})
        clip = bool(cfg.env.clip_actions) if cfg.env.name in EPISODE_TASKS else False
        policy = episode_policy(env, features, 1, normalizer=normalizer, clip_actions=clip, policy=inner)
    finally:
        if not env.is_closed:  # a user's SerialEnv, built for its specs and never started, is
            env.close()  # closed already, and torchrl's close() of it raises
    theta = eta[trial].to(policy.dtype)
    policy.set_theta(theta.reshape(1, -1))
    return LearnedPolicy(cfg, theta, policy, int(state["iteration"]), trials=int(eta.shape[0]), obs_dim=obs_dim)


def main(argv: list[str] | None = None) -> None:
    """Console script ``pgpe-eval RUN``: the mean policy θ = η of each trial of a run (or of one),
    on fresh episodes of the run's env; ``--gif`` renders one episode of an ``env=gym`` or reach task."""
    p = parser()
    args = p.parse_args(argv)
    if args.every is not None and not args.gif:  # before session 44 it was ignored without a word
        p.error("--every sets the GIF's frame stride: it needs --gif PATH")
    _evaluate_run(args)


def parser():
    """``pgpe-eval``'s argument parser."""
    import argparse

    def at_least(low: int):  # the argument's value checked as argparse parses it, before any work
        def parse(text: str) -> int:
            try:
                value = int(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
            if value < low:
                raise argparse.ArgumentTypeError(f"must be ≥ {low}, got {value}")
            return value
        return parse

    parser = argparse.ArgumentParser(prog="pgpe-eval", description=main.__doc__)
    parser.add_argument("run", help="a run directory (its newest checkpoint) or a checkpoint file")
    parser.add_argument("--trial", type=at_least(0), default=None, help="one trial (default: every trial)")
    parser.add_argument("--episodes", type=at_least(1), default=10, help="fresh episodes per trial (default 10)")
    parser.add_argument("--seed", type=at_least(0), default=0, help="the env's seed (default 0)")
    parser.add_argument("--gif", default=None, help="env=gym or a reach task: write one episode of the trial (default 0) as a GIF")
    parser.add_argument("--every", type=at_least(1), default=None, help="with --gif: every k-th frame (default 2)")
    return parser


def _evaluate_run(args) -> None:
    try:
        if args.gif:
            from pgpe_rl.envs.render import check_gif_path

            check_gif_path(args.gif, "--gif")  # before the run is loaded and evaluated
        first = load_policy(args.run, 0 if args.trial is None else args.trial)
        if args.gif and not can_render(first.cfg.env.name):  # before the evaluation, not after it
            raise ValueError(f"--gif renders env=gym and the reach tasks; this run's env.name is {str(first.cfg.env.name)!r}")
        trials = [args.trial] if args.trial is not None else range(first.trials)
        print(f"{first.cfg.algo.name} on {first.cfg.env.name}, checkpoint of iteration {first.iteration}: "
              f"return of the mean policy over {args.episodes} episodes (seed {args.seed})")
        for trial in trials:
            policy = first if trial == (args.trial or 0) else load_policy(args.run, trial)
            r = policy.evaluate(episodes=args.episodes, seed=args.seed)
            se = float(r.std(unbiased=True)) / len(r) ** 0.5 if len(r) > 1 else 0.0
            print(f"trial {trial}: {float(r.mean()):.3f} ± {se:.3f}")
        if args.gif:
            print(f"wrote {first.save_animation(args.gif, seed=args.seed, every=2 if args.every is None else args.every)}")
    except (FileNotFoundError, ValueError, CheckpointError) as err:
        print(f"pgpe-eval: {type(err).__name__}: {err}", file=__import__("sys").stderr)
        raise SystemExit(1) from None
