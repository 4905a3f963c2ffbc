"""What the humanoid reaching experiments share (thesis §4.3.3; Figs 4.9–4.15): the schema, the
training of the compared methods through :func:`pgpe_rl.train.train`, the learning-curve figure,
and the episodes of the learned policies (traces, filmstrips, reach times).

Setup (§4.3.3, the same for the three tasks): N = 3 episodes per iteration, T = 100, γ = 0.9,
ε = 0.1/‖∇ρĴ‖ (``env.default_lr``), η₀ ~ N(0, 1) per coordinate, τ₀ = 1, 10 trials batched,
50 fresh test episodes per evaluation; the data-reuse methods reuse all previous data (their
``configs/algo`` files: ``window: null``), Truncated IW-PGPE-OB only the last 5 iterations.
The task (model, action parametrisation, control cost) is ``pgpe_rl.envs.HumanoidReachEnv``.

Choices the thesis leaves open, made here:

* **Evaluation every ``eval_every`` iterations**, not every iteration: an evaluation is
  10 trials × (50 + 50) episodes × 100 steps = 10⁵ MuJoCo steps (50 θ ~ p(θ|ρ) and 50 of the
  mean policy θ = η; the train loop always evaluates both), 30 times a training iteration. The
  training itself does not depend on it (counter-based seeding, ``pgpe_rl.train``).
* **All methods start from the same initial policies**: the train loop draws η₀ (PGPE) and the
  REINFORCE mean parameters M₀ from the same seeded generator, in the same layout (Θ row-major
  ``[ℓ, k]``), so trial m of every method starts at the same Θ₀; only the exploration differs
  (τ₀ = 1 on θ for PGPE, σ₀ = 1 on the actions for REINFORCE).
* **Parameters at intermediate iterations** (the iteration-20 policy of Fig 4.10) come from a
  second run of the same config stopped there: with counter-based seeding a run of 20 iterations
  is the first 20 iterations of the longer run, bit for bit. The recipes check it: the shorter
  run's last evaluation must equal the longer run's evaluation at that iteration.
* **"The learned policy"** of the pictures is the mean policy θ = η of one trial (the test
  episodes are otherwise random draws θ ~ p(θ|ρ)); the **typical episode** of a filmstrip is the
  trial whose mean policy has the median return among the 10 (the env is deterministic, so one
  episode per θ says everything). Traces (Fig 4.10) are means over the 10 trials' mean policies.
* **"Reaching"** the target: the hand–target distance below ``reach_radius`` = 5 cm (the target
  sphere is drawn with radius 4 cm).
* **Checkpoints** of the training runs are deleted after each run (``keep_checkpoints=false``):
  with all data reused, the store of IW-REINFORCE-OB holds every trajectory (≈ 260 MB on
  9-DoF); the runs' ``scalars.csv`` (ESS, max weight, τ, ...), ``config.yaml`` and the final
  parameters ``params.pt`` are kept.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np
import torch
from omegaconf import DictConfig

from pgpe_rl.experiments.common import check_train_overrides, experiment_figure, save_figure, start_over

__all__ = [
    "ReachingConfig",
    "MethodRun",
    "compose_train_config",
    "train_methods",
    "curve_rows",
    "trial_rows",
    "plot_learning_curves",
    "final_summary",
    "mean_policy_theta",
    "mean_policy_rollout",
    "typical_trial",
    "reach_step",
    "reach_text",
    "train_snapshot",
    "save_episode_filmstrip",
    "learned_policy_film",
    "scaled",
    "train_and_report",
]

#: the iterations whose policies the reach report checks besides the final one (Figs 4.10, 4.11)
REACH_ITERATIONS = (20, 50)

#: The thesis' methods of §4.3.3 (``configs/algo`` names), in the order of its list.
THESIS_METHODS = ["iw_reinforce_ob", "niw_pgpe_ob", "pgpe_ob", "iw_pgpe_ob"]


@dataclass
class ReachingConfig:
    """The schema shared by ``fig4_9``, ``fig4_12`` and ``fig4_14`` (each sets its own defaults
    in ``configs/experiment/<id>.yaml``)."""

    quick: bool = False
    seed: int = 0
    out_dir: Optional[str] = None
    env: str = "reach_2dof"  # configs/env/<env>.yaml
    methods: list[str] = field(default_factory=lambda: list(THESIS_METHODS))  # configs/algo names
    iterations: int = 50
    episodes: int = 3  # N per iteration and trial
    trials: int = 10
    eval_episodes: int = 50
    eval_every: int = 5
    film_method: str = "iw_pgpe_ob"  # whose learned policy the filmstrip shows
    film_steps: list[int] = field(default_factory=lambda: [0, 1, 2, 4, 6, 10, 20, 100])
    camera: str = "side"  # a camera of the model: side | front
    frame_width: int = 160
    frame_height: int = 200
    reach_radius: float = 0.05  # [m]: the hand "reaches" the target below this distance
    keep_checkpoints: bool = False
    # Extra Hydra overrides of every training run (diagnostics, e.g. ["algo.explore.eta0_std=0"]); the
    # thesis' setup is the empty list.
    train_overrides: list[str] = field(default_factory=list)
    # Only for fig4_9 (Fig 4.10): the iterations whose policies the traces show besides the
    # initial and the final one (the thesis: 20 and 50).
    trace_iterations: list[int] = field(default_factory=list)


#: The cameras of ``pgpe_rl/envs/assets/upper_body.xml``.
CAMERAS = ("side", "front")


def check_config(cfg: DictConfig) -> None:
    """What a reach recipe uses only after training, checked before it (:func:`check_recipe_config`
    calls it): before session 44 ``methods=[pgpe_ob]`` (without the film method), ``film_method=nope``,
    ``camera=top`` and ``film_steps=[500]`` failed after every run had trained (fig4_14: ~9 min), with
    a bare KeyError for the first two (an outside probe).

    Raises:
        ValueError: naming the key and the value.
    """
    if cfg.film_method not in cfg.methods:
        raise ValueError(f"film_method={cfg.film_method!r}: the filmstrip and the paired comparison show one of the "
                         f"methods the recipe trains, methods={list(cfg.methods)!r}: add it there, or name one of them")
    if cfg.camera not in CAMERAS:
        raise ValueError(f"camera={cfg.camera!r}: the model's cameras are {', '.join(CAMERAS)}")
    if not cfg.reach_radius > 0:
        raise ValueError(f"reach_radius={cfg.reach_radius!r}: must be > 0 [m]")
    if len(set(cfg.methods)) != len(cfg.methods):
        raise ValueError(f"methods={list(cfg.methods)!r}: a method is named twice (each trains into runs/<method>)")
    size = scaled(cfg)
    first = check_train_overrides("train_overrides", _own_overrides(cfg, size, cfg.methods[0], "OUT", size["iterations"],
                                  size["eval_every"]), cfg.train_overrides, compose_train_config)
    if cfg.quick:  # the smoke sizes replace film_steps and trace_iterations
        return
    horizon = int(first.env.horizon)
    bad = [s for s in cfg.film_steps if not 0 <= s <= horizon]
    if bad:
        raise ValueError(f"film_steps={list(cfg.film_steps)!r}: {bad} outside the episode's steps 0..{horizon}")
    bad = [i for i in cfg.trace_iterations if not 0 <= i <= cfg.iterations]
    if bad:
        raise ValueError(f"trace_iterations={list(cfg.trace_iterations)!r}: {bad} outside the run's iterations 0..{cfg.iterations}")


#: The sizes ``quick=true`` replaces by the smoke version's (:func:`scaled`).
QUICK_FIXES = ("iterations", "trials", "eval_episodes", "eval_every", "film_steps", "trace_iterations", "frame_width",
               "frame_height")

def scaled(cfg: DictConfig) -> dict[str, Any]:
    """The run's sizes: the config's, or a seconds-long version with ``quick=true``."""
    if not cfg.quick:
        return {
            "iterations": cfg.iterations, "trials": cfg.trials, "eval_episodes": cfg.eval_episodes,
            "eval_every": cfg.eval_every, "film_steps": list(cfg.film_steps),
            "trace_iterations": list(cfg.trace_iterations),
            "size": (cfg.frame_width, cfg.frame_height),
        }
    return {
        "iterations": 4, "trials": 2, "eval_episodes": 2, "eval_every": 2,
        "film_steps": [0, 2, 4], "trace_iterations": [2] if cfg.trace_iterations else [],
        "size": (64, 80),
    }


def compose_train_config(overrides: list[str]) -> DictConfig:
    """The packaged training config (``configs/config.yaml``) with Hydra overrides, composed in
    process; inside a running Hydra app (a recipe) its already initialised search path is used."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from pgpe_rl.config import register_configs

    register_configs()
    if GlobalHydra.instance().is_initialized():
        return compose("config", overrides=overrides)
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        return compose("config", overrides=overrides)


@dataclass
class MethodRun:
    """One method's training run: its label, the train loop's result and its wall time."""

    algo: str
    label: str
    result: Any  # pgpe_rl.train.TrainResult
    wall_s: float
    cfg: DictConfig


def _own_overrides(cfg: DictConfig, size: dict[str, Any], algo: str, run_dir: str, iterations: int, eval_every: int) -> list[str]:
    """What the recipe sets in a method's training config (``cfg.train_overrides`` come after)."""
    return [f"env={cfg.env}", f"algo={algo}", "logger=none", "logger.csv=true",
            f"seed={cfg.seed}", f"iterations={iterations}", f"episodes={cfg.episodes}",
            f"trials={size['trials']}", f"eval_episodes={size['eval_episodes']}",
            f"eval_every={eval_every}", f"checkpoint_every={max(iterations, 1)}", f"out_dir={run_dir}"]


def _train_one(cfg: DictConfig, size: dict[str, Any], algo: str, run_dir: str, iterations: int, eval_every: int,
               params_at: tuple[int, ...] = ()) -> MethodRun:
    from pgpe_rl.train import train

    tcfg = compose_train_config([*_own_overrides(cfg, size, algo, run_dir, iterations, eval_every), *cfg.train_overrides])
    t0 = time.perf_counter()
    start_over(run_dir)  # a rerun into the same out_dir regenerates the run
    res = train(tcfg, run_dir, params_at=params_at)
    wall = time.perf_counter() - t0
    if not cfg.keep_checkpoints:
        shutil.rmtree(os.path.join(run_dir, "checkpoints"), ignore_errors=True)
    torch.save(res.params, os.path.join(run_dir, "params.pt"))  # the final ρ (or M, σ), [M, ...]
    return MethodRun(algo, str(tcfg.algo.name), res, wall, tcfg)


def train_methods(cfg: DictConfig, out: str, size: dict[str, Any]) -> dict[str, MethodRun]:
    """Train every method of ``cfg.methods`` (10 trials batched per method); runs under
    ``<out>/runs/<algo>``."""
    runs = {}
    for algo in cfg.methods:
        # the parameters at the iterations the reach report checks (pgpe_rl.experiments.reach_report)
        run = _train_one(cfg, size, algo, os.path.join(out, "runs", algo), size["iterations"], size["eval_every"],
                         params_at=REACH_ITERATIONS)
        print(f"  {run.label}: {run.wall_s:.1f} s", flush=True)
        runs[algo] = run
    return runs


def train_snapshot(cfg: DictConfig, out: str, size: dict[str, Any], algo: str, iteration: int, full: MethodRun) -> tuple[MethodRun, bool]:
    """The parameters of ``algo`` after ``iteration`` iterations: the same run, stopped there.

    Returns the run and whether its last evaluation equals the full run's evaluation at that
    iteration (when the full run evaluated there; otherwise True): the check that the two runs
    are the same run.
    """
    run = _train_one(cfg, size, algo, os.path.join(out, "runs", f"{algo}_it{iteration}"), iteration, max(iteration, 1))
    steps = full.result.eval_steps.tolist()
    same = True
    if iteration in steps:
        i = steps.index(iteration)
        same = bool(torch.equal(run.result.expected_return[-1], full.result.expected_return[i])
                    and torch.equal(run.result.mean_policy_return[-1], full.result.mean_policy_return[i]))
    return run, same


def _mean_se(y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and standard error over the trials (last dim)."""
    y = y.to(torch.float64)
    se = y.std(-1) / math.sqrt(y.shape[-1]) if y.shape[-1] > 1 else torch.zeros(y.shape[:-1], dtype=y.dtype)
    return y.mean(-1), se


def curve_rows(runs: dict[str, MethodRun]) -> list[dict[str, Any]]:
    """One CSV row per (method, evaluation): mean ± se over trials of the expected return
    (θ ~ p(θ|ρ), or the Gaussian policy for REINFORCE) and of the mean policy's return."""
    rows = []
    for run in runs.values():
        r = run.result
        em, es = _mean_se(r.expected_return)
        mm, ms = _mean_se(r.mean_policy_return)
        for i, it in enumerate(r.eval_steps.tolist()):
            rows.append({
                "method": run.label, "iteration": int(it), "trials": int(r.expected_return.shape[-1]),
                "expected_return_mean": float(em[i]), "expected_return_se": float(es[i]),
                "mean_policy_return_mean": float(mm[i]), "mean_policy_return_se": float(ms[i]),
            })
    return rows


def trial_rows(runs: dict[str, MethodRun]) -> list[dict[str, Any]]:
    """One CSV row per (method, evaluation, trial): the per-trial numbers behind ``curve_rows``
    (trial m of every method starts from the same Θ₀, so differences can be paired)."""
    rows = []
    for run in runs.values():
        r = run.result
        for i, it in enumerate(r.eval_steps.tolist()):
            for m in range(r.expected_return.shape[-1]):
                rows.append({"method": run.label, "iteration": int(it), "trial": m,
                             "expected_return": float(r.expected_return[i, m]),
                             "mean_policy_return": float(r.mean_policy_return[i, m])})
    return rows


def plot_learning_curves(runs: dict[str, MethodRun], path: str, title: str, eval_episodes: int) -> None:
    """Average expected return over trials against iterations (mean ± se), one line per method
    (the thesis' Figs 4.9, 4.12, 4.14), beside the mean policy's return."""
    fig, axes = experiment_figure(ncols=2, size=(5.2, 3.8))
    for ax, attr, name in ((axes[0, 0], "expected_return", f"expected return ({eval_episodes} test episodes, θ ~ p(θ|ρ))"),
                           (axes[0, 1], "mean_policy_return", "return of the mean policy (θ = η; REINFORCE: mean action)")):
        for run in runs.values():
            r = run.result
            x = r.eval_steps.numpy()
            m, se = _mean_se(getattr(r, attr))
            ax.errorbar(x, m.numpy(), yerr=se.numpy(), marker="o", ms=3, capsize=2, label=run.label)
        ax.set_xlabel("iteration")
        ax.set_ylabel("return")
        ax.set_title(name, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    save_figure(fig, path)


def final_summary(runs: dict[str, MethodRun], focus: Optional[str] = None) -> dict[str, Any]:
    """Headline numbers: each method's final and average (over evaluations) expected return,
    mean ± se over trials, its wall time, which method is best by each, and the paired
    differences (same Θ₀ per trial) of the final expected return of ``focus`` (a key of
    ``runs``: the method of the claim) minus each other method, mean ± se over trials."""
    out: dict[str, Any] = {}
    final, area = {}, {}
    for run in runs.values():
        m, se = _mean_se(run.result.expected_return)
        per_trial_area = run.result.expected_return.to(torch.float64).mean(0)
        am, ase = _mean_se(per_trial_area)
        final[run.label], area[run.label] = float(m[-1]), float(am)
        out[run.label] = {
            "final_expected_return": float(m[-1]), "final_expected_return_se": float(se[-1]),
            "mean_over_evaluations": float(am), "mean_over_evaluations_se": float(ase),
            "final_mean_policy_return": float(run.result.mean_policy_return.to(torch.float64).mean(-1)[-1]),
            "wall_time_s": round(run.wall_s, 1),
        }
    best = max(final, key=final.get)
    second = max((k for k in final if k != best), key=final.get, default=None)
    if focus is not None:
        mine = runs[focus].result.expected_return[-1].to(torch.float64)
        paired = {}
        for algo, run in runs.items():
            if algo != focus:
                dm, dse = _mean_se(mine - run.result.expected_return[-1].to(torch.float64))
                paired[run.label] = {"mean": float(dm), "se": float(dse)}
        out[f"paired_final_difference_{runs[focus].label}_minus"] = paired
    out["best_final"] = best
    out["best_mean_over_evaluations"] = max(area, key=area.get)
    if second is not None:
        se2 = math.hypot(out[best]["final_expected_return_se"], out[second]["final_expected_return_se"])
        out["best_final_margin_over_second"] = final[best] - final[second]
        out["best_final_margin_in_se"] = (final[best] - final[second]) / se2 if se2 > 0 else float("inf")
    return out


def train_and_report(cfg: DictConfig, out: str, rid: str, title: str) -> tuple[dict[str, Any], dict[str, MethodRun], dict[str, Any]]:
    """What every reaching recipe does first: train the methods of ``cfg`` (same Θ₀ per trial),
    write ``<rid>.csv`` (curves) and ``<rid>_trials.csv``, plot ``<rid>.png`` and summarise.
    ``title`` gets ``" (M trials, N = n, mean ± se)"`` appended. Returns ``(size, runs, headline)``."""
    from pgpe_rl.experiments.common import write_csv

    size = scaled(cfg)
    runs = train_methods(cfg, out, size)
    write_csv(f"{out}/{rid}.csv", curve_rows(runs))
    write_csv(f"{out}/{rid}_trials.csv", trial_rows(runs))
    plot_learning_curves(runs, f"{out}/{rid}.png", f"{title} ({size['trials']} trials, N = {cfg.episodes}, mean ± se)",
                         size["eval_episodes"])
    return size, runs, {"methods": final_summary(runs, focus=cfg.film_method)}


def mean_policy_theta(params: dict[str, torch.Tensor]) -> torch.Tensor:
    """θ ``[M, d]`` of each trial's mean policy: η (PGPE) or the REINFORCE mean parameters M
    flattened row-major (the layout of θ)."""
    if "eta" in params:
        return params["eta"].detach()
    return params["mu"].detach().flatten(-2)


def mean_policy_rollout(train_cfg: DictConfig, theta: torch.Tensor):
    """One episode of each θ ``[M, d]`` (the env is deterministic): the env and its rollout
    TensorDict ``[M, T]`` (with ``("next", "distance")``, ``("next", "control_cost")``)."""
    from pgpe_rl.collectors import collect_linear
    from pgpe_rl.train import build_env, build_features

    env = build_env(train_cfg.env, theta.shape[0])
    feats = build_features(train_cfg.env, env)
    batch = collect_linear(env, feats, theta.unsqueeze(-2), horizon=train_cfg.env.horizon, gamma=train_cfg.env.gamma)
    return env, batch.trajectories.squeeze(1), batch.returns.squeeze(-1)


def typical_trial(returns: torch.Tensor) -> int:
    """The trial whose return is the median (the lower median for an even count)."""
    order = torch.argsort(returns.to(torch.float64), stable=True)
    return int(order[(len(order) - 1) // 2])


def reach_step(distance: np.ndarray, radius: float, stay: bool = True) -> Optional[int]:
    """The first time step (1-based, as in the traces) with the distance below ``radius`` (and,
    with ``stay``, below it from there to the end of the episode), or None."""
    inside = np.asarray(distance) < radius
    if not stay:
        hits = np.flatnonzero(inside)
        return int(hits[0] + 1) if len(hits) else None
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    return int(outside[-1] + 2) if len(outside) else 1


def reach_text(distance: np.ndarray, radius: float) -> str:
    """A caption: from which step the hand stays within ``radius`` of the target."""
    r = reach_step(distance, radius)
    cm = f"{100 * radius:g} cm"
    if r is None:
        return f"hand not within {cm} at the end (final distance {100 * float(distance[-1]):.0f} cm)"
    return f"hand within {cm} of the target from step {r}"


def save_episode_filmstrip(env, rollout, episode: int, steps: list[int], path: str, title: str,
                           camera: str, size: tuple[int, int]) -> np.ndarray:
    """Render one episode of a rollout and save the frames at ``steps`` (0 = the initial pose) as
    a filmstrip; returns the episode's joint angles ``[T + 1, nq]`` (the model's joint order)."""
    from pgpe_rl.envs.render import episode_qpos, render_frames, save_filmstrip

    qpos = episode_qpos(env, rollout, episode)
    frames = render_frames(env.model, qpos, width=size[0], height=size[1], camera=camera)
    save_filmstrip(path, frames, steps, title=title)
    return qpos


def learned_policy_film(cfg: DictConfig, size: dict[str, Any], run: MethodRun, path: str, figure: str) -> dict[str, Any]:
    """A filmstrip (``path``, a PNG) and an animation (``<id>_reach.gif`` beside it for a ``path``
    ``<id>_filmstrip.png``, every step at 20 fps: real time) of the typical episode of ``run``'s
    final mean policies (the trial with the median return), and what it shows: the env, the
    rollout ``[M, T]``, the returns ``[M]``, the distances ``[M, T]``, the trial shown, its joint
    angles ``[T + 1, nq]``, the animation's path and a summary."""
    from pgpe_rl.envs.render import episode_qpos, render_frames, save_animation, save_filmstrip

    env, td, returns = mean_policy_rollout(run.cfg, mean_policy_theta(run.result.params))
    d = td.get(("next", "distance"))[..., 0].double().numpy()
    i = typical_trial(returns)
    its = int(run.result.eval_steps[-1])
    # save_episode_filmstrip's steps, with the frames kept for the animation (rendered once)
    qpos = episode_qpos(env, td, i)
    frames = render_frames(env.model, qpos, width=size["size"][0], height=size["size"][1], camera=cfg.camera)
    save_filmstrip(path, frames, size["film_steps"],
                   title=f"{figure}: {run.label}, iteration {its}, trial {i} (median return of {len(returns)}); "
                         f"{reach_text(d[i], cfg.reach_radius)}")
    gif = str(path).removesuffix(".png").removesuffix("_filmstrip") + "_reach.gif"
    save_animation(frames, gif, fps=20)  # the control period is 50 ms
    reach = [reach_step(d[j], cfg.reach_radius) for j in range(len(d))]
    summary = {
        "trial": i, "return": float(returns[i]), "reach_step": reach[i],
        "first_step_within_radius": reach_step(d[i], cfg.reach_radius, stay=False),
        "distance_at_steps_1_to_12": [round(float(x), 4) for x in d[i, :12]],
        "final_distance": float(d[i, -1]),
        "final_distance_per_trial": [round(float(x), 4) for x in d[:, -1]],
        "reach_step_per_trial": reach,
        # the train loop's last evaluation of θ = η averaged 50 copies of this same episode
        "max_abs_diff_to_train_eval": float((returns - run.result.mean_policy_return[-1].to(returns.dtype)).abs().max()),
    }
    return {"env": env, "rollout": td, "returns": returns, "distance": d, "trial": i, "qpos": qpos, "animation": gif,
            "summary": summary}
