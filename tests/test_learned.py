"""``pgpe_rl.learned.load_policy``: a run's mean policy θ = η rebuilt from its checkpoint acts as
the run applied it (the same returns as the run's own evaluation, the normaliser's map of the
trial asked for, the clip), and renders a Gymnasium episode."""

from __future__ import annotations

import glob

import numpy as np
import pytest
import torch

from pgpe_rl.checkpoint import latest_checkpoint
from pgpe_rl.learned import load_policy, main
from pgpe_rl.train import train

from .training._util import compose_cfg

QUIET = ("logger=none",)


@pytest.fixture(scope="module")
def point_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("point")
    train(compose_cfg("env=torchrl", "env.make=pgpe_rl.envs.examples:point", "env.horizon=20", "trials=2",
                      "episodes=6", "eval_episodes=2", "iterations=4", *QUIET), run_dir=str(run))
    return str(run)


def test_the_mean_policy_returns_what_the_run_scored_it(point_run):
    """The Point env is deterministic: each trial's θ = η earns exactly the run's last
    eval/mean_policy return."""
    ckpt = latest_checkpoint(point_run)
    scored = ckpt["eval"]["mean_policy"][-1]
    for trial in range(2):
        policy = load_policy(point_run, trial=trial)
        assert policy.iteration == 4
        assert torch.equal(policy.theta, ckpt["loss"]["hyper_policy.eta"][trial])
        returns = policy.evaluate(episodes=2, seed=3)
        assert returns.tolist() == [float(scored[trial])] * 2
    assert not torch.equal(ckpt["loss"]["hyper_policy.eta"][0], ckpt["loss"]["hyper_policy.eta"][1])


def test_it_acts_as_clip_of_theta_times_features(point_run):
    policy = load_policy(point_run, trial=1)
    w, b = policy.theta.tolist()
    s = np.array([[3.0], [0.5], [-40.0]])
    want = np.clip(s[:, 0] * w + b, -1.0, 1.0)
    got = policy(s)
    assert isinstance(got, np.ndarray) and got.shape == (3, 1)
    np.testing.assert_allclose(got[:, 0], want, rtol=1e-12, atol=1e-12)
    one = policy(torch.tensor([0.5], dtype=torch.float32))
    assert isinstance(one, torch.Tensor) and one.shape == (1,)
    assert float(one) == pytest.approx(want[1], abs=1e-6)
    with pytest.raises(ValueError, match=r"observation must be \[o\] or \[B, o\] with o = 1; got \(2, 2\)"):
        policy(np.zeros((2, 2)))


def test_a_checkpoint_file_and_bad_arguments(point_run, tmp_path):
    newest = sorted(glob.glob(f"{point_run}/checkpoints/ckpt_*.pt"))[-1]
    assert torch.equal(load_policy(newest, 0).theta, load_policy(point_run, 0).theta)
    with pytest.raises(ValueError, match=r"trial must be an int in \[0, 2\)"):
        load_policy(point_run, trial=2)
    with pytest.raises(FileNotFoundError, match="neither a run directory nor a checkpoint file"):
        load_policy(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_policy(tmp_path)
    with pytest.raises(ValueError, match="render env=gym and the reach tasks; this run.s env.name is .torchrl."):
        load_policy(point_run).frames()
    with pytest.raises(ValueError, match="episodes must be a positive int"):
        load_policy(point_run).evaluate(episodes=0)
    # before session 44: horizon=0 ran the run's horizon, seed=-1 failed inside torchrl without
    # naming it, 1.5 was cut to 1 and 2**40 accepted
    policy = load_policy(point_run)
    for horizon in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match=r"horizon must be a positive int or None \(the run's env.horizon = "):
            policy.evaluate(episodes=1, horizon=horizon)
    for seed in (-1, 1.5, 2**40, None, True):
        with pytest.raises(ValueError, match=r"seed must be an int in \[0, 2\*\*32\)"):
            policy.evaluate(episodes=1, seed=seed)
    assert policy.evaluate(episodes=1, seed=2**32 - 1, horizon=1).shape == (1,)
    with pytest.raises(ValueError, match=r"observation \[row, coordinate\] contains a non-finite value nan at index \(0, 0\)"):
        policy(np.array([np.nan] * policy.obs_dim))


@pytest.mark.parametrize("algo", ["reinforce_ob", "iw_reinforce_ob"])
def test_a_reinforce_runs_mean_action_returns_what_the_run_scored_it(tmp_path, algo):
    """The REINFORCE family's learned policy is the mean action a = Mᵀφ(s) (θ = M row-major); the
    reach task is deterministic, so each trial's earns exactly the run's last eval/mean_policy return
    (before, load_policy refused the family)."""
    train(compose_cfg("env=reach_2dof", f"algo={algo}", "trials=2", "episodes=3", "eval_episodes=1", "iterations=2", *QUIET),
          run_dir=str(tmp_path))
    ckpt = latest_checkpoint(str(tmp_path))
    mu, scored = ckpt["loss"]["policy.mu"], ckpt["eval"]["mean_policy"][-1]
    assert not torch.equal(mu[0], mu[1]) and abs(float(scored[0] - scored[1])) > 1e-3
    for trial in range(2):
        policy = load_policy(tmp_path, trial=trial)
        assert torch.equal(policy.theta, mu[trial].flatten())
        # the run scored it in the fused loop of the thesis' tasks, evaluate() through TorchRL's
        # collector: the same episode up to the env's float32 rounding (~3e-8)
        np.testing.assert_allclose(policy.evaluate(episodes=2, seed=5).numpy(), [float(scored[trial])] * 2, rtol=1e-6, atol=1e-6)


def test_a_gym_reinforce_runs_mean_action_returns_what_the_run_scored_it(tmp_path):
    """env=torchrl (episodes that end early, through TorchRL's collector) with IW-REINFORCE-OB: the
    run's mean-action episodes run without the action noise, so on the deterministic Point env
    each trial's a = Mᵀφ(s) earns exactly the run's last eval/mean_policy return, while the
    Gaussian policy's own episodes (eval/expected_return) do not."""
    train(compose_cfg("env=torchrl", "env.make=pgpe_rl.envs.examples:point", "env.horizon=20", "algo=iw_reinforce_ob",
                      "trials=2", "episodes=6", "eval_episodes=2", "iterations=3", *QUIET), run_dir=str(tmp_path))
    ckpt = latest_checkpoint(str(tmp_path))
    mu, scored, expected = ckpt["loss"]["policy.mu"], ckpt["eval"]["mean_policy"][-1], ckpt["eval"]["expected"][-1]
    assert not torch.equal(mu[0], mu[1])
    for trial in range(2):
        policy = load_policy(tmp_path, trial=trial)
        assert torch.equal(policy.theta, mu[trial].flatten())
        assert policy.evaluate(episodes=2, seed=3).tolist() == [float(scored[trial])] * 2
        assert float(expected[trial]) != float(scored[trial])


def test_a_normalised_gym_policy_applies_its_trials_map_and_renders(tmp_path):
    """InvertedPendulum with the normaliser: trial 1's action is clip(θᵀ[(s − μ₁)/σ₁; 1], ±3) with
    trial 1's row of the checkpoint's map, not trial 0's; one rendered episode as a GIF."""
    pytest.importorskip("gymnasium", reason="the gym extra is not installed")
    from PIL import Image

    train(compose_cfg("env=gym", "env.id=InvertedPendulum-v5", "env.horizon=50", "env.normalize_obs=true", "trials=2",
                      "episodes=4", "eval_episodes=1", "iterations=2", *QUIET), run_dir=str(tmp_path))
    saved = latest_checkpoint(str(tmp_path))["episode_task"]["normalizer"]
    assert not torch.equal(saved["loc"][0], saved["loc"][1])
    policy = load_policy(tmp_path, trial=1)
    s = np.random.default_rng(0).normal(size=(5, 4))
    z = (s - saved["loc"][1].numpy()) / saved["scale"][1].numpy()
    want = np.clip(np.concatenate([z, np.ones((5, 1))], 1) @ policy.theta.numpy().reshape(5, 1), -3.0, 3.0)
    np.testing.assert_allclose(policy(s), want.astype(np.float32), rtol=1e-6, atol=1e-6)
    frames = policy.frames(seed=0, horizon=4)
    assert frames.dtype == np.uint8 and frames.ndim == 4 and 2 <= frames.shape[0] <= 5 and frames.shape[-1] == 3
    assert frames.any()
    path = policy.save_animation(tmp_path / "ip.gif", seed=0, horizon=4, size=(96, 96))
    with pytest.raises(ValueError, match=r"path='.*ip\.mp4': the animation is written as a GIF"):
        policy.save_animation(tmp_path / "ip.mp4", seed=0, horizon=4)
    assert not (tmp_path / "ip.mp4").exists()
    with Image.open(path) as gif:
        assert gif.size == (96, 96) and gif.n_frames == frames.shape[0]


def test_the_console_script_prints_each_trials_mean_policy_return(point_run, capsys, tmp_path):
    main([point_run, "--episodes", "2", "--seed", "3"])
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("IW-PGPE-OB on torchrl, checkpoint of iteration 4")
    want = [load_policy(point_run, t).evaluate(episodes=2, seed=3) for t in range(2)]
    assert out[1:] == [f"trial {t}: {float(r.mean()):.3f} ± 0.000" for t, r in enumerate(want)]
    main([point_run, "--trial", "1", "--episodes", "1"])
    assert capsys.readouterr().out.splitlines()[1:] == [f"trial 1: {float(want[1][0]):.3f} ± 0.000"]
    for argv, why in (([point_run, "--gif", str(tmp_path / "x.gif")], "--gif renders env=gym and the reach tasks; this run's env.name is 'torchrl'"),
                      # a GIF written into x.png before session 42
                      ([point_run, "--gif", str(tmp_path / "x.png")], "x.png': the animation is written as a GIF; give a file name ending in .gif"),
                      ([str(tmp_path / "none")], "neither a run directory nor a checkpoint file"),
                      ([point_run, "--trial", "5"], "trial must be an int in [0, 2)")):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 1 and why in capsys.readouterr().err
    assert not (tmp_path / "x.gif").exists() and not (tmp_path / "x.png").exists()


def test_the_console_scripts_bad_arguments_are_refused_before_any_work(point_run, capsys):
    """--every 0 (a ZeroDivisionError after the evaluation, before session 41), --every −1 (an
    error naming fps), --seed −1 (one not naming --seed), --episodes 0, --trial −1: argparse's
    error naming the option, exit 2, nothing printed on stdout; a file that is not a checkpoint
    (the run's config.yaml: a traceback of "pop from empty list" before) gets one line."""
    import os

    for argv, why in ((["--every", "0"], "argument --every: must be ≥ 1, got 0"),
                      (["--every", "-1"], "argument --every: must be ≥ 1, got -1"),
                      (["--seed", "-1"], "argument --seed: must be ≥ 0, got -1"),
                      (["--episodes", "0"], "argument --episodes: must be ≥ 1, got 0"),
                      (["--trial", "-1"], "argument --trial: must be ≥ 0, got -1"),
                      (["--episodes", "two"], "argument --episodes: expected an integer, got 'two'"),
                      (["--every", "3"], "--every sets the GIF's frame stride: it needs --gif PATH")):  # ignored before session 44
        with pytest.raises(SystemExit) as stop:
            main([point_run, *argv])
        captured = capsys.readouterr()
        assert stop.value.code == 2 and why in captured.err and not captured.out, (argv, captured)
    with pytest.raises(SystemExit) as stop:
        main([os.path.join(point_run, "config.yaml")])
    captured = capsys.readouterr()
    assert stop.value.code == 1 and "config.yaml is not a pgpe_rl checkpoint (not a file torch.save wrote" in captured.err
    assert "Traceback" not in captured.err


class _Drift:
    """A 1-D drift task without rendering: its ``__init__`` takes no ``render_mode``."""

    def __init__(self):
        import gymnasium as gym

        self.observation_space = gym.spaces.Box(-10.0, 10.0, (1,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)

    def reset(self, seed=None, options=None):
        self.s = np.ones(1)
        return self.s.copy(), {}

    def step(self, a):
        self.s = self.s + a
        return self.s.copy(), -float(abs(self.s[0])), False, False, {}

    def render(self):
        return None


def _drift_env(render_mode_kwarg: bool, render=_Drift.render):
    import gymnasium as gym

    class Env(gym.Env):
        metadata = {"render_modes": []}
        __init__ = (lambda self, render_mode=None: _Drift.__init__(self)) if render_mode_kwarg else _Drift.__init__
        reset, step = _Drift.reset, _Drift.step

    Env.render = render
    return Env


def _render_without_pygame(self):
    """As Gymnasium's classic-control tasks render where pygame is not installed."""
    from gymnasium.error import DependencyNotInstalled

    raise DependencyNotInstalled('pygame is not installed, run `pip install "gymnasium[classic-control]"`')


def test_a_task_whose_renderer_is_not_installed_gets_one_line_from_the_console_script(tmp_path, capsys):
    """pgpe-eval --gif on a task whose render() needs a missing package (Pendulum-v1 without
    pygame): the returns, then one line naming env.id and the package, exit 1, no GIF; before, a
    traceback of Gymnasium's DependencyNotInstalled."""
    gym = pytest.importorskip("gymnasium", reason="the gym extra is not installed")
    env_id = "PgpeTestDriftNoPygame-v0"
    gym.register(env_id, entry_point=_drift_env(True, _render_without_pygame), max_episode_steps=5)
    train(compose_cfg("env=gym", f"env.id={env_id}", "env.horizon=5", "trials=1", "episodes=2", "eval_episodes=1",
                      "iterations=1", *QUIET), run_dir=str(tmp_path))
    with pytest.raises(SystemExit) as stop:
        main([str(tmp_path), "--episodes", "1", "--gif", str(tmp_path / "x.gif")])
    out = capsys.readouterr()
    assert stop.value.code == 1 and out.out.splitlines()[1].startswith("trial 0: ")
    assert out.err.strip().splitlines() == [
        f"pgpe-eval: ValueError: env.id='{env_id}' cannot be rendered: its render() needs a package that is not "
        'installed: pygame is not installed, run `pip install "gymnasium[classic-control]"`']
    assert not (tmp_path / "x.gif").exists()


@pytest.mark.parametrize(("takes_render_mode", "why"), [
    (False, r"render_mode='rgb_array'\) raised TypeError: .*render_mode"),
    (True, r"its render\(\) returned NoneType , not an RGB image \[H, W, 3\] \(the task's render_modes: \[\]\)"),
])
def test_a_task_that_cannot_render_gets_an_error_naming_the_id(tmp_path, takes_render_mode, why):
    """pgpe-eval --gif / frames() on a user's task without an rgb_array render: a ValueError naming
    env.id (pgpe-eval prints it and exits 1), not Gymnasium's raw TypeError or numpy's on None."""
    gym = pytest.importorskip("gymnasium", reason="the gym extra is not installed")
    env_id = f"PgpeTestDrift{int(takes_render_mode)}-v0"
    gym.register(env_id, entry_point=_drift_env(takes_render_mode), max_episode_steps=5)
    train(compose_cfg("env=gym", f"env.id={env_id}", "env.horizon=5", "trials=1", "episodes=2", "eval_episodes=1",
                      "iterations=1", *QUIET), run_dir=str(tmp_path))
    with pytest.raises(ValueError, match=rf"env\.id='{env_id}' cannot be rendered: .*{why}"):
        load_policy(tmp_path).frames(seed=0)


def test_a_reach_runs_mean_policy_is_rendered_and_written_by_the_console_script(tmp_path, capsys):
    """The reach tasks render through MuJoCo's offscreen renderer (the recipes' films): frames() of
    trial t is the episode of that trial's η from the checkpoint, and ``pgpe-eval --gif`` writes it
    (before, --gif refused every task but env=gym)."""
    from PIL import Image

    from pgpe_rl.train import build_env, build_features
    from pgpe_rl.trainers.video import EVERY, reach_frames

    train(compose_cfg("env=reach_2dof", "trials=2", "episodes=3", "eval_episodes=1", "iterations=1", *QUIET),
          run_dir=str(tmp_path))
    eta = latest_checkpoint(str(tmp_path))["loss"]["hyper_policy.eta"]
    policy = load_policy(tmp_path, trial=1)
    frames = policy.frames(seed=0)
    env = build_env(policy.cfg.env, 1)
    want = reach_frames(policy.cfg.env, build_features(policy.cfg.env, env), eta[1], None, seed=0)
    env.close()
    assert frames.shape == (policy.cfg.env.horizon // EVERY + 1, 120, 160, 3) and np.array_equal(frames, want)
    assert not np.array_equal(frames, load_policy(tmp_path, trial=0).frames(seed=0))  # trial 0's η acts otherwise

    main([str(tmp_path), "--trial", "1", "--episodes", "1", "--gif", str(tmp_path / "reach.gif")])
    assert f"wrote {tmp_path / 'reach.gif'}" in capsys.readouterr().out
    with Image.open(tmp_path / "reach.gif") as gif:
        assert gif.size == (160, 120) and gif.n_frames >= 2


def test_a_recipes_method_run_without_checkpoints_loads_from_its_params(tmp_path):
    """The reach recipes delete their runs' checkpoints (keep_checkpoints=false) and keep
    config.yaml and params.pt: before session 44 load_policy (pgpe-eval) refused these runs (an
    outside probe). It now builds the same mean policy from them as from the checkpoint."""
    import shutil

    from pgpe_rl.train import train

    from .training._util import compose_cfg

    run = tmp_path / "runs" / "iw_pgpe_ob"
    res = train(compose_cfg("env=reach_2dof", "trials=2", "episodes=2", "iterations=2", "eval_episodes=1", "env.horizon=10",
                            "logger=none"), run_dir=str(run))
    want = [load_policy(run, t) for t in range(2)]
    shutil.rmtree(run / "checkpoints")
    torch.save(res.params, run / "params.pt")  # what pgpe_rl.experiments.reaching keeps
    for t in range(2):
        got = load_policy(run, t)
        assert torch.equal(got.theta, want[t].theta) and got.iteration == want[t].iteration == 2
        assert torch.equal(got.evaluate(episodes=1, seed=3), want[t].evaluate(episodes=1, seed=3))
    with pytest.raises(FileNotFoundError, match=r"no checkpoint in .*\(a recipe's output: its methods' runs are .*runs/<method>\)"):
        load_policy(tmp_path)
