"""kill -9 at several points (one of them inside a checkpoint write), then resume: the final ρ equals
the uninterrupted run's bit for bit, and no (tag, step) appears twice in TensorBoard or the CSV."""

from __future__ import annotations

import csv
import glob
import os
import signal
import time

import pytest
import torch

from pgpe_rl.checkpoint import latest_checkpoint
from pgpe_rl.train import train

from ._util import cli, compose_cfg, same_state, tb_scalars

ARGS = ["env=toy", "trials=2", "episodes=6", "iterations=24", "eval_episodes=8", "logger.progress=false", "logger.plot=false"]


def _wait_for(path, proc, timeout=900.0):  # a guard against hangs, not a speed check
    t0 = time.monotonic()
    while not os.path.exists(path):
        if proc.poll() is not None:
            raise AssertionError(f"the run ended before the kill point:\n{proc.stdout.read()}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("timed out waiting for the kill point")
        time.sleep(0.01)


def _ckpt_iters(run_dir):
    return sorted(int(os.path.basename(p)[5:13]) for p in glob.glob(os.path.join(run_dir, "checkpoints", "ckpt_*.pt")))


def _kill(proc):
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    proc.stdout.close()


def _tmp_files(run_dir):
    return glob.glob(os.path.join(run_dir, "checkpoints", ".*.tmp"))


def _kill_twice_then_finish(tmp_path, args, iterations, first, second):
    """Run ``args`` from the CLI, kill -9 it inside the write of checkpoint ``first`` and again
    after checkpoint ``second - 1`` (``second`` not begun), resume to the end; return the run's
    directory and its last checkpoint."""
    run_dir = str(tmp_path / "run")
    ckpts = os.path.join(run_dir, "checkpoints")
    overrides = [*args, f"out_dir={run_dir}", f"hydra.run.dir={tmp_path / 'hydra'}"]
    # The kill points are where the run pauses itself (PGPE_RL_FAULT_PAUSE, pgpe_rl._io), not
    # moments in time: the test does not depend on the machine's load.
    # 1. kill inside a checkpoint write: the temporary file is written, os.replace has not happened
    p = cli(overrides, cwd=str(tmp_path), env={"PGPE_RL_FAULT_PAUSE": f"ckpt_{first:08d}.pt:inside"})
    _wait_for(os.path.join(ckpts, f"ckpt_{first:08d}.pt.paused-inside"), p)
    _kill(p)
    assert _tmp_files(run_dir), "the kill was not inside a write"
    assert _ckpt_iters(run_dir)[-1] == first - 1

    # 2. resume, and kill again between checkpoints (second - 1 written, second not begun), after it
    #    has logged further
    p = cli([f"resume={run_dir}", f"hydra.run.dir={tmp_path / 'hydra2'}"], cwd=str(tmp_path),
            env={"PGPE_RL_FAULT_PAUSE": f"ckpt_{second:08d}.pt:before"})
    _wait_for(os.path.join(ckpts, f"ckpt_{second:08d}.pt.paused-before"), p)
    assert not _tmp_files(run_dir), "the resumed run left the killed write's temporary file"
    _kill(p)
    assert _ckpt_iters(run_dir)[-1] == second - 1

    # 3. resume to the end
    p = cli([f"resume={run_dir}", f"hydra.run.dir={tmp_path / 'hydra3'}"], cwd=str(tmp_path))
    out, _ = p.communicate(timeout=900)
    assert p.returncode == 0, out
    final = latest_checkpoint(run_dir)
    assert final["iteration"] == iterations
    return run_dir, final


def _each_tag_and_step_once(run_dir, ref, iterations):
    scalars = tb_scalars(os.path.join(run_dir, "tb"))
    dupes = {k: v for k, v in scalars.items() if len(v) > 1}
    assert not dupes, dupes
    steps = sorted(s for t, s in scalars if t == "eval/expected_return")
    assert steps == list(range(iterations + 1))
    with open(os.path.join(run_dir, "scalars.csv")) as f:
        rows = [(r["tag"], int(r["step"])) for r in csv.DictReader(f)]
    assert len(rows) == len(set(rows)) == len(scalars)
    # the TB values are those of the uninterrupted run (float32 in the event file)
    for (tag, step), (value,) in scalars.items():
        if tag == "eval/expected_return":
            assert abs(value - ref.expected_return[step].mean().item()) < 1e-5


def test_kill_minus_nine_then_resume_is_bit_identical(tmp_path):
    ref = train(compose_cfg(*ARGS, "logger=none"), run_dir=str(tmp_path / "reference"))
    run_dir, final = _kill_twice_then_finish(tmp_path, ARGS, 24, first=4, second=10)
    loss_state = final["loss"]
    assert torch.equal(loss_state["hyper_policy.eta"], ref.params["eta"])
    assert torch.equal(loss_state["hyper_policy.tau"], ref.params["tau"])
    assert torch.equal(final["eval"]["expected"], ref.expected_return)
    _each_tag_and_step_once(run_dir, ref, 24)


def test_kill_minus_nine_then_resume_a_gym_run_is_bit_identical(tmp_path):
    """The same faults on the path of Gymnasium ids, with the most state a run there holds: episodes
    that end early (InvertedPendulum), the observation normaliser, IW-PGPE-OB+'s window, restarts
    and kept search. The last checkpoint's ρ, store, normaliser and evaluations are the
    uninterrupted run's bit for bit."""
    pytest.importorskip("gymnasium", reason="the gym extra (part of the test extra) is not installed")
    args = ["env=gym", "env.id=InvertedPendulum-v5", "env.horizon=100", "env.normalize_obs=true",
            "algo=iw_pgpe_ob_plus", "trials=2", "episodes=6", "eval_episodes=2", "iterations=9",
            "logger.progress=false", "logger.plot=false", "logger.video_every=null"]
    ref_dir = str(tmp_path / "reference")
    ref = train(compose_cfg(*args, "logger.tensorboard=false"), run_dir=ref_dir)
    run_dir, final = _kill_twice_then_finish(tmp_path, args, 9, first=3, second=6)
    want = latest_checkpoint(ref_dir)
    for key in ("loss", "store", "episode_task", "options", "eval"):
        assert same_state(final[key], want[key]), key
    assert torch.equal(final["loss"]["hyper_policy.eta"], ref.params["eta"])
    assert torch.equal(final["eval"]["expected"], ref.expected_return)
    _each_tag_and_step_once(run_dir, ref, 9)


def test_resume_without_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train(compose_cfg(*ARGS, f"resume={tmp_path}"))


def test_a_flipped_byte_in_the_newest_checkpoints_eta_falls_back_and_ends_bit_identical(tmp_path):
    from pgpe_rl.checkpoint import checkpoint_path

    run_dir = str(tmp_path / "run")
    args = ["env=toy", "trials=2", "episodes=6", "iterations=6", "eval_episodes=8", "logger=none"]
    ref = train(compose_cfg(*args), run_dir=run_dir)
    newest = checkpoint_path(run_dir, 6)
    eta = torch.load(newest, weights_only=True)["loss"]["hyper_policy.eta"]
    raw = eta.contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()
    with open(newest, "rb") as f:
        data = bytearray(f.read())
    at = data.find(raw)
    assert at >= 0
    data[at + 3] ^= 0x10  # one byte of η[0, 0]'s mantissa
    with open(newest, "wb") as f:
        f.write(bytes(data))
    assert not torch.equal(torch.load(newest, weights_only=True)["loss"]["hyper_policy.eta"], eta)
    with pytest.warns(RuntimeWarning, match=r"skipping unusable checkpoint: corrupt checkpoint .*ckpt_00000006.pt"):
        res = train(compose_cfg(*args, f"resume={run_dir}"))
    assert torch.equal(res.params["eta"], ref.params["eta"]) and torch.equal(res.params["tau"], ref.params["tau"])
    assert torch.equal(latest_checkpoint(run_dir)["loss"]["hyper_policy.eta"], ref.params["eta"])


def test_a_finished_run_resumed_with_more_iterations_goes_on_as_the_longer_run(tmp_path):
    """``resume=<dir> iterations=N`` (train(..., iterations=N)) runs a finished run on: its ρ, its
    evaluations and its logged history equal a run started with iterations=N, bit for bit, and its
    config.yaml says N. Before, iterations=N beside resume was dropped without a word."""
    from pgpe_rl.config import ConfigError

    args = ["env=toy", "trials=2", "episodes=4", "eval_episodes=4", "logger=none"]
    ref = train(compose_cfg(*args, "iterations=5"), run_dir=str(tmp_path / "ref"))
    run_dir = tmp_path / "run"
    train(compose_cfg(*args, "iterations=3"), run_dir=str(run_dir))
    res = train(compose_cfg(f"resume={run_dir}"), iterations=5)
    assert torch.equal(res.expected_return, ref.expected_return) and torch.equal(res.mean_policy_return, ref.mean_policy_return)
    assert latest_checkpoint(str(run_dir))["history"] == latest_checkpoint(str(tmp_path / "ref"))["history"]
    assert torch.equal(latest_checkpoint(str(run_dir))["loss"]["hyper_policy.eta"],
                       latest_checkpoint(str(tmp_path / "ref"))["loss"]["hyper_policy.eta"])
    assert "\niterations: 5\n" in (run_dir / "config.yaml").read_text()
    with pytest.raises(ConfigError, match=rf"iterations=4: the run resume={run_dir} has finished 5 iterations"):
        train(compose_cfg(f"resume={run_dir}"), iterations=4)
    with pytest.raises(ValueError, match=r"change a resumed run"):
        train(compose_cfg(*args), run_dir=str(tmp_path / "new"), iterations=5)


def test_ctrl_c_inside_a_checkpoint_write_says_how_to_resume_and_the_resumed_run_is_bit_identical(tmp_path):
    """SIGINT (Ctrl-C) while checkpoint 4 is being written: before session 41 the run printed a
    ~90-line KeyboardInterrupt traceback and no word of resume=. Now: a few lines naming the last
    checkpoint and the command that continues the run, exit status 130, no temporary file left;
    and that command ends where the uninterrupted run ends."""
    args = [a if not a.startswith("iterations=") else "iterations=8" for a in ARGS]
    ref = train(compose_cfg(*args, "logger=none"), run_dir=str(tmp_path / "reference"))
    run_dir = str(tmp_path / "run")
    p = cli([*args, f"out_dir={run_dir}", f"hydra.run.dir={tmp_path / 'hydra'}"], cwd=str(tmp_path),
            env={"PGPE_RL_FAULT_PAUSE": "ckpt_00000004.pt:inside"}, terminal_sigint=True)
    _wait_for(os.path.join(run_dir, "checkpoints", "ckpt_00000004.pt.paused-inside"), p)
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=300)
    assert p.returncode == 130, out
    assert "Traceback" not in out and len(out.strip().splitlines()) <= 3, out
    assert f"keeps the checkpoint of iteration 3; continue the run with\n    pgpe-train resume={run_dir}" in out, out
    assert _ckpt_iters(run_dir)[-1] == 3 and not _tmp_files(run_dir)
    p = cli([f"resume={run_dir}", f"hydra.run.dir={tmp_path / 'hydra2'}"], cwd=str(tmp_path))
    out, _ = p.communicate(timeout=900)
    assert p.returncode == 0, out
    final = latest_checkpoint(run_dir)
    assert final["iteration"] == 8
    assert torch.equal(final["loss"]["hyper_policy.eta"], ref.params["eta"])
    assert torch.equal(final["loss"]["hyper_policy.tau"], ref.params["tau"])


def test_train_with_cfg_resume_applies_iterations_and_refuses_what_it_would_not_apply(tmp_path):
    """From Python, train(cfg) with cfg.resume dropped every other setting of cfg without a word
    before session 44: ``iterations=6`` ran nothing, ``episodes``/``seed``/``algo.optim.lr`` were
    ignored, and run_dir= was replaced by cfg.resume (an outside probe). It now does what
    pgpe-train resume=<dir> does with the same settings: iterations runs the run on, any other
    changed key is refused naming it, and a config that asks nothing (resume=<dir> alone, or the
    run's own overrides again) continues as before."""
    from omegaconf import OmegaConf

    from pgpe_rl.config import ConfigError, TrainConfig

    args = ["env=toy", "trials=2", "episodes=4", "eval_episodes=4", "logger=none"]
    ref = train(compose_cfg(*args, "iterations=5"), run_dir=str(tmp_path / "ref"))
    run_dir = str(tmp_path / "run")
    train(compose_cfg(*args, "iterations=2"), run_dir=run_dir)
    for bad, keys in [(["episodes=6"], "episodes"), (["seed=7", "algo.optim.lr=0.3"], "algo.optim.lr, seed")]:
        with pytest.raises(ConfigError, match=rf"^{keys}: train\(cfg\) with cfg.resume={run_dir} continues the run"):
            train(compose_cfg(*args, "iterations=3", f"resume={run_dir}", *bad))
    with pytest.raises(ConfigError, match=r"iterations: cfg asks 3 and train\(iterations=...\) 4; give one"):
        train(compose_cfg(*args, "iterations=3", f"resume={run_dir}"), iterations=4)
    with pytest.raises(ValueError, match=r"a resumed run continues in its own directory"):
        train(compose_cfg(*args, f"resume={run_dir}"), run_dir=str(tmp_path / "elsewhere"))
    assert _ckpt_iters(run_dir)[-1] == 2  # every refusal before anything ran
    train(compose_cfg(*args, "iterations=3", f"resume={run_dir}"))  # the run's own overrides, iterations=3: on to 3
    assert _ckpt_iters(run_dir)[-1] == 3
    train(OmegaConf.structured(TrainConfig(resume=run_dir)))  # asks nothing: 3 stays 3
    cfg = compose_cfg(f"resume={run_dir}")
    cfg.iterations = 5
    res = train(cfg, run_dir=run_dir)  # resume=<dir> alone with iterations=5: on to 5
    assert _ckpt_iters(run_dir)[-1] == 5
    assert torch.equal(res.params["eta"], ref.params["eta"]) and torch.equal(res.params["tau"], ref.params["tau"])


def test_a_finished_keep_best_run_resumed_with_more_iterations_goes_on_from_its_search(tmp_path):
    """IW-PGPE-OB+ (algo.restart.keep_best) ends a run on its best search: the last checkpoint's ρ
    is that search's. Before session 44 ``resume=<dir> iterations=N`` went on from there, and took
    other steps than a run started with N (an outside probe: toy, iteration 7 on). The checkpoint
    now keeps the search as it was, and the resumed run goes on from it: ρ at the end equals the
    longer run's bit for bit, and so does every evaluation after the first run's last one (which
    scored the best search it ended on)."""
    args = ["env=toy", "algo=iw_pgpe_ob_plus", "trials=2", "episodes=4", "eval_episodes=4", "logger=none"]
    ref = train(compose_cfg(*args, "iterations=10"), run_dir=str(tmp_path / "ref"))
    run_dir = str(tmp_path / "run")
    first = train(compose_cfg(*args, "iterations=6"), run_dir=run_dir)
    ended = latest_checkpoint(run_dir)["options"]["restart"]
    assert int(ended["live"][0]) == 5
    assert bool((ended["live"][1] != first.params["eta"]).any()), "no trial ended on an earlier search: the test shows nothing"
    res = train(compose_cfg(f"resume={run_dir}"), iterations=10)
    assert torch.equal(res.params["eta"], ref.params["eta"]) and torch.equal(res.params["tau"], ref.params["tau"])
    assert torch.equal(res.mean_policy_return[-4:], ref.mean_policy_return[-4:])
    assert torch.equal(res.expected_return[-4:], ref.expected_return[-4:])
