"""``pgpe-train`` refuses a bad config before Hydra writes anything (its callback
:class:`~pgpe_rl.train.ValidateFirst` runs :func:`~pgpe_rl.train.check_config` on every job's
config, a sweep's included), and ``resume=<dir>`` continues in ``<dir>`` without a new directory.

Most configs go in-process through the callback Hydra calls; three subprocesses check the wiring
of the real command (nothing under its working directory or output root afterwards)."""

from __future__ import annotations

import os
import re

import pytest
import torch
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from hydra.types import RunMode
from omegaconf import open_dict

from pgpe_rl.config import register_configs
from pgpe_rl.train import ValidateFirst, release_run_dir, train

from ._util import cli, compose_cfg

TOY = ["env=toy", "trials=2", "episodes=4", "iterations=2", "eval_episodes=2", "logger=none"]

# (overrides, what stderr must name: the full key and the value)
BAD = [
    (["algo.optim.lr=-1"], "algo.optim.lr=-1.0"),
    (["algo.explore.tau0=inf"], "algo.explore.tau0=inf: must be a finite number"),
    (["algo.explore.eta0_std=inf"], "algo.explore.eta0_std=inf: must be a finite number"),
    (["algo.explore.tau0=nan"], "algo.explore.tau0=nan: must be a finite number"),
    (["algo.explore.tau0=0.01"], "algo.explore.tau0=0.01: below the floor algo.explore.tau_floor=0.05"),
    (["algo=reinforce_ob", "algo.explore.tau0=0.01"], "algo.explore.tau0=0.01: below the floor algo.explore.tau_floor=0.05"),
    (["algo.truncation=inf"], "algo.truncation=inf"),
    (["+algo.lrr=0.1"], "algo.lrr"),  # a key the schema does not have, added with +
    (["algo=pgpe_ob_sys", "episodes=9"], "episodes=9: symmetric sampling needs an even number"),
    (["episodes=0"], "episodes=0"),
    (["env.gamma=1.5"], "env.gamma=1.5"),
    (["algo.baseline=moving", "algo.weighting=importance"], "algo.baseline='moving'"),
    (["collector.workers=3", "trials=1", "episodes=2"], "collector.workers=3"),
]


def _refused(capsys, *overrides: str) -> str:
    """Run the callback's check on the config Hydra composes from ``overrides`` (a run); returns
    what it wrote to stderr, failing if it let the config through."""
    register_configs()
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        cfg = compose("config", overrides=list(overrides), return_hydra_config=True)
    with pytest.raises(SystemExit) as stop:
        ValidateFirst().on_run_start(config=cfg)
    assert stop.value.code == 1
    return capsys.readouterr().err


@pytest.mark.parametrize("overrides,key", BAD, ids=[" ".join(o) for o, _ in BAD])
def test_a_bad_config_is_refused_by_the_callback_naming_the_key(capsys, overrides, key):
    err = _refused(capsys, *overrides)
    assert key in err, err
    assert "Nothing was written" in err


def test_a_good_config_passes_the_callback_unchanged(tmp_path):
    from pgpe_rl.train import RUN_LOCK, release_run_dir

    register_configs()
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        cfg = compose("config", overrides=[*TOY, f"hydra.run.dir={tmp_path / 'run'}"], return_hydra_config=True)
    before = cfg.hydra.run.dir
    ValidateFirst().on_run_start(config=cfg)
    assert cfg.hydra.run.dir == before and cfg.hydra.output_subdir == ".hydra"
    # the run's directory is taken for this process before Hydra writes into it
    assert os.listdir(tmp_path / "run") == [RUN_LOCK]
    release_run_dir(before)
    assert os.listdir(tmp_path / "run") == []


def test_a_run_directory_in_use_by_another_process_is_refused_and_a_dead_ones_is_taken_over(tmp_path, capsys):
    """Two pgpe-train started in the same second got one default directory (its name is to the
    second), pruned each other's checkpoints and wrote every (tag, step) twice; resume=<dir> while
    the run still went was accepted too. Now a run takes its directory (<dir>/.pgpe_rl.lock: host
    and pid) before anything is written, and a second process is refused; a lock left by a process
    that is gone (kill -9) is taken over, and the lock goes when the run ends."""
    import socket
    import subprocess

    from pgpe_rl.train import RUN_LOCK, RunDirectoryError

    run_dir = tmp_path / "run"
    train(compose_cfg(*TOY, "iterations=2"), run_dir=str(run_dir))
    assert not (run_dir / RUN_LOCK).exists()
    other = subprocess.Popen(["sleep", "60"])  # a live process of this host: "the other run"
    try:
        (run_dir / RUN_LOCK).write_text(f"{socket.gethostname()} {other.pid}\n")
        before = _files(run_dir)
        busy = rf"is in use by another run \({re.escape(socket.gethostname())} pid {other.pid}\)"
        with pytest.raises(RunDirectoryError, match=rf"the run directory {re.escape(str(run_dir))} {busy}"):
            train(compose_cfg(*TOY, f"resume={run_dir}"), iterations=3)
        err = _refused(capsys, f"resume={run_dir}", "iterations=3")  # the CLI: before Hydra writes a file
        assert f"RunDirectoryError: resume {run_dir} " in err and "in use by another run" in err, err
        fresh = tmp_path / "fresh"
        fresh.mkdir()
        (fresh / RUN_LOCK).write_text(f"{socket.gethostname()} {other.pid}\n")
        err = _refused(capsys, *TOY, f"hydra.run.dir={fresh}")
        assert f"RunDirectoryError: hydra.run.dir {fresh} " in err and "in use by another run" in err, err
        assert _files(run_dir) == before and os.listdir(fresh) == [RUN_LOCK]
    finally:
        other.kill()
        other.wait()
    # the other process is gone (as after kill -9): its lock is taken over, and released at the end
    from pgpe_rl.checkpoint import latest_checkpoint

    train(compose_cfg(*TOY, f"resume={run_dir}"), iterations=3)
    assert latest_checkpoint(str(run_dir))["iteration"] == 3 and not (run_dir / RUN_LOCK).exists()


def test_the_packaged_config_runs_the_callback():
    """The wiring: Hydra instantiates hydra.callbacks of configs/config.yaml, so pgpe-train (and
    recipes/train.py) run the check."""
    from hydra.utils import instantiate

    register_configs()
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        cfg = compose("config", return_hydra_config=True)
    assert [type(instantiate(c)) for c in cfg.hydra.callbacks.values()] == [ValidateFirst]


def test_every_job_of_a_sweep_is_checked_before_the_first_runs(capsys):
    """algo.optim.lr=1 is a good job and would run first; the bad second job stops the sweep before it."""
    register_configs()
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        hydra = GlobalHydra.instance().hydra
        cfg = hydra.compose_config("config", ["algo.optim.lr=1,-1", "seed=0", *TOY], run_mode=RunMode.MULTIRUN)
        with pytest.raises(SystemExit):
            ValidateFirst().on_multirun_start(config=cfg)
        err = capsys.readouterr().err
        assert "algo.optim.lr=-1.0: must be > 0" in err and "the multirun job algo.optim.lr=-1" in err, err
        good = hydra.compose_config("config", ["seed=0,1", *TOY], run_mode=RunMode.MULTIRUN)
        ValidateFirst().on_multirun_start(config=good)  # both jobs pass


def test_a_forked_child_leaves_its_parents_run_directory_held(tmp_path):
    """A collection worker forked from the run inherits the table of held directories; its exit
    must not remove the run's lock (release_run_dir acts in the process that claimed only)."""
    from pgpe_rl.train import RUN_LOCK, claim_run_dir

    import warnings

    claim_run_dir(str(tmp_path / "r"))
    with warnings.catch_warnings():  # an xdist worker has threads: Python warns of fork there; the child only exits
        warnings.simplefilter("ignore", DeprecationWarning)
        pid = os.fork()
    if pid == 0:  # the child
        release_run_dir(str(tmp_path / "r"))
        os._exit(0)
    os.waitpid(pid, 0)
    assert (tmp_path / "r" / RUN_LOCK).exists()
    release_run_dir(str(tmp_path / "r"))
    assert not (tmp_path / "r" / RUN_LOCK).exists()


def test_an_out_dir_that_is_a_file_is_refused_in_one_line(tmp_path, capsys):
    """Hydra's FileExistsError traceback before session 43."""
    (tmp_path / "f").write_text("mine")
    err = _refused(capsys, *TOY, f"out_dir={tmp_path / 'f'}")
    assert f"RunDirectoryError: out_dir {tmp_path / 'f'} is a file, not a directory" in err, err
    assert (tmp_path / "f").read_text() == "mine"


def test_a_sweep_of_resumes_is_checked_as_a_resume_before_any_directory(tmp_path, capsys):
    """-m resume=<dir> seed=0,1: each job would change the resumed run's seed. Before session 43
    Hydra made the sweep's directories and each job then stopped with a traceback; now the sweep
    stops before any, naming the key, as a single resume does. iterations=N is allowed."""
    run_dir = tmp_path / "run"
    train(compose_cfg(*TOY), run_dir=str(run_dir))
    register_configs()
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        hydra = GlobalHydra.instance().hydra
        cfg = hydra.compose_config("config", [f"resume={run_dir}", "seed=0,1", f"hydra.sweep.dir={tmp_path / 'sweep'}"],
                                   run_mode=RunMode.MULTIRUN)
        with pytest.raises(SystemExit) as stop:
            ValidateFirst().on_multirun_start(config=cfg)
        err = capsys.readouterr().err
        assert stop.value.code == 1 and "ConfigError: seed: resume=<dir> continues the run with the config" in err, err
        assert "(the multirun job resume=" in err and err.count(" seed=0)") == 1 and not (tmp_path / "sweep").exists(), err
        ok = hydra.compose_config("config", [f"resume={run_dir}", "iterations=3,4"], run_mode=RunMode.MULTIRUN)
        ValidateFirst().on_multirun_start(config=ok)
        bad = hydra.compose_config("config", [f"resume={run_dir}", "iterations=1,4"], run_mode=RunMode.MULTIRUN)
        with pytest.raises(SystemExit):
            ValidateFirst().on_multirun_start(config=bad)
        assert f"iterations=1: the run resume={run_dir} has finished 2 iterations" in capsys.readouterr().err


def test_resume_without_a_checkpoint_is_refused(tmp_path, capsys):
    err = _refused(capsys, f"resume={tmp_path / 'nowhere'}")
    assert f"resume='{tmp_path / 'nowhere'}': no checkpoint" in err, err


def test_resume_continues_in_its_own_directory(tmp_path):
    run_dir = tmp_path / "run"
    train(compose_cfg(*TOY), run_dir=str(run_dir))
    register_configs()
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        cfg = compose("config", overrides=[f"resume={run_dir}"], return_hydra_config=True)
    ValidateFirst().on_run_start(config=cfg)
    # Hydra's run_job creates hydra.run.dir and writes hydra.output_subdir there
    assert cfg.hydra.run.dir == str(run_dir) and cfg.hydra.output_subdir is None
    release_run_dir(str(run_dir))  # the callback took it for this process


def test_a_checked_resume_reads_its_checkpoint_once(tmp_path, monkeypatch):
    """pgpe-train checks resume=<dir> (ValidateFirst) and then runs it: the run takes the state
    the check read instead of reading the checkpoint again, and ends where a plain resume does;
    a directory that changed in between is read again."""
    import pgpe_rl.train as T

    run_dir = tmp_path / "run"
    full = train(compose_cfg(*TOY, "iterations=4"), run_dir=str(run_dir))
    os.unlink(run_dir / "checkpoints" / "ckpt_00000004.pt")  # resume from iteration 3
    reads = []
    real = T.latest_checkpoint
    monkeypatch.setattr(T, "latest_checkpoint", lambda d: reads.append(d) or real(d))
    cfg = compose_cfg(f"resume={run_dir}")
    T.check_config(cfg, keep_checkpoint=True)
    res = train(cfg)
    assert reads == [str(run_dir)]  # the check's read only
    for k in full.params:
        assert torch.equal(full.params[k], res.params[k]), k
    assert not T._CHECKED  # taken, not held on
    T.check_config(cfg, keep_checkpoint=True)
    os.unlink(run_dir / "checkpoints" / "ckpt_00000004.pt")  # the resumed run's last: the directory changed
    train(cfg)
    assert len(reads) == 3  # read again
    T.check_config(cfg)  # without keep_checkpoint nothing is held
    assert not T._CHECKED


# ---------------------------------------------------------------------------- the real command
def _tree(root) -> list[str]:
    return sorted(os.path.relpath(os.path.join(d, n), root) for d, ds, fs in os.walk(root) for n in ds + fs)


def test_the_command_leaves_nothing_behind_for_a_bad_run_or_sweep(tmp_path):
    """cwd is the output root: without the check Hydra would have made outputs/<date>/<time>_…
    (or, for the sweep, multirun/… with the first job's run) with .hydra/ and train.log."""
    procs = [
        (cli(["algo.optim.lr=-1", *TOY], cwd=str(tmp_path)), "algo.optim.lr=-1.0: must be > 0"),
        (cli(["-m", "algo.optim.lr=1,-1", *TOY], cwd=str(tmp_path)), "algo.optim.lr=-1.0"),
        # a choice its StrEnum does not list: Hydra itself refuses it while composing
        (cli(["env.name=nowhere", *TOY], cwd=str(tmp_path)), "Invalid value 'nowhere', expected one of [toy, cartpole, mountain_car, reach_2dof, reach_4dof, reach_9dof, gym, torchrl]\n"
         "    full_key: env.name"),
    ]
    for p, key in procs:
        out, _ = p.communicate(timeout=900)
        assert p.returncode == 1, out
        assert key in out, out[-3000:]
    assert _tree(tmp_path) == []


def test_resume_makes_no_new_directory_and_reports_the_runs_own_config(tmp_path):
    """The command line's defaults are IW-PGPE-OB on mountain car with 10 trials; the resumed run
    is PGPE-OB on the toy with 2 trials, and the summary says so."""
    run_dir = tmp_path / "run"
    train(compose_cfg(*TOY, "algo=pgpe_ob"), run_dir=str(run_dir))
    before = _tree(tmp_path)
    os.unlink(run_dir / "checkpoints" / "ckpt_00000002.pt")  # resume from iteration 1
    p = cli([f"resume={run_dir}"], cwd=str(tmp_path))
    out, _ = p.communicate(timeout=900)
    assert p.returncode == 0, out
    assert re.search(rf"^PGPE-OB on toy: .* \(2 trials\); run directory {re.escape(str(run_dir))}$", out, re.M), out
    # the same files, train.log (Hydra's job log, appended to on a resume) aside; no .hydra/
    assert [f for f in _tree(tmp_path) if f != "run/train.log"] == before


def _files(root) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_new_run_is_refused_a_directory_that_holds_a_run_and_the_run_is_kept(tmp_path, capsys):
    """Before, a second run into the same directory wrote its checkpoints over the first's, and the
    first's later ones (here iteration 3) stayed beside them: resume and load_policy read those."""
    from pgpe_rl.train import RunDirectoryError

    run_dir = tmp_path / "run"
    train(compose_cfg(*TOY, "iterations=3"), run_dir=str(run_dir))
    before = _files(run_dir)
    with pytest.raises(RunDirectoryError, match=rf"the run directory {re.escape(str(run_dir))} already holds a run "
                                                r"\(checkpoints of iterations \d+-3\).*resume="):
        train(compose_cfg(*TOY, "seed=1"), run_dir=str(run_dir))
    err = _refused(capsys, *TOY, f"hydra.run.dir={run_dir}")  # the CLI: before Hydra writes .hydra/ there
    assert f"RunDirectoryError: hydra.run.dir {run_dir} already holds a run" in err and "Nothing was written" in err, err
    assert _files(run_dir) == before
    train(compose_cfg(*TOY), run_dir=str(tmp_path / "empty_dir_is_fine"))


def test_a_sweep_over_any_key_gets_one_directory_per_job(tmp_path, capsys):
    """The sweep subdir was seed${seed}: a sweep over another key (algo.optim.lr=0.5,1) put both jobs in
    seed0, the second overwriting the first. Now ${hydra.job.num}_seed${seed}; a subdir that still
    maps two jobs to one directory is refused before the first job runs."""
    register_configs()
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        hydra = GlobalHydra.instance().hydra
        sweep = ["algo.optim.lr=0.5,1", *TOY, f"hydra.sweep.dir={tmp_path}"]
        cfg = hydra.compose_config("config", sweep, run_mode=RunMode.MULTIRUN)
        ValidateFirst().on_multirun_start(config=cfg)  # one directory per job: passes
        loader = GlobalHydra.instance().config_loader()
        dirs = []
        for num, job in enumerate([["algo.optim.lr=0.5", *TOY], ["algo.optim.lr=1", *TOY]]):
            job_cfg = loader.load_sweep_config(cfg, job)
            with open_dict(job_cfg):
                job_cfg.hydra.job.num = num
            dirs.append(os.path.join(job_cfg.hydra.sweep.dir, str(job_cfg.hydra.sweep.subdir)))
        assert dirs == [str(tmp_path / "0_seed0"), str(tmp_path / "1_seed0")]
        clash = hydra.compose_config("config", [*sweep, "hydra.sweep.subdir=seed${seed}"], run_mode=RunMode.MULTIRUN)
        with pytest.raises(SystemExit):
            ValidateFirst().on_multirun_start(config=clash)
    err = capsys.readouterr().err
    assert "RunDirectoryError: hydra.sweep.subdir='seed${seed}' puts the jobs algo.optim.lr=0.5" in err, err
    assert f"in one directory {tmp_path / 'seed0'}" in err and "${hydra.job.num}" in err, err
    assert not list(tmp_path.iterdir())


def test_a_setting_beside_resume_is_refused_unless_it_is_iterations_or_progress(tmp_path, capsys):
    """A resumed run keeps the config it was started with; before, pgpe-train resume=<dir>
    algo.optim.lr=0.3 ran the old lr and said nothing."""
    run_dir = tmp_path / "run"
    train(compose_cfg(*TOY), run_dir=str(run_dir))
    err = _refused(capsys, f"resume={run_dir}", "algo.optim.lr=0.3", "seed=4")
    assert "ConfigError: algo.optim.lr, seed: resume=<dir> continues the run with the config it was started with" in err, err
    err = _refused(capsys, f"resume={run_dir}", "iterations=1")
    assert f"iterations=1: the run resume={run_dir} has finished 2 iterations" in err, err
    register_configs()
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        cfg = compose("config", overrides=[f"resume={run_dir}", "iterations=5", "logger.progress=false"],
                      return_hydra_config=True)
    ValidateFirst().on_run_start(config=cfg)  # passes: the run goes on to 5 iterations
    release_run_dir(str(run_dir))


def test_out_dir_is_the_runs_one_directory(tmp_path):
    """``out_dir=X``: Hydra's .hydra/ and log go to X with the run's files; before session 41 they
    went to a second directory under outputs/ (and a refusal named hydra.run.dir, not out_dir)."""
    out = tmp_path / "run"
    p = cli([*TOY, f"out_dir={out}"], cwd=str(tmp_path))
    text, _ = p.communicate(timeout=600)
    assert p.returncode == 0, text
    assert (out / ".hydra" / "config.yaml").exists() and (out / "config.yaml").exists() and (out / "checkpoints").is_dir()
    assert not (tmp_path / "outputs").exists(), sorted(os.listdir(tmp_path / "outputs"))
    p = cli([*TOY, "seed=1", f"out_dir={out}"], cwd=str(tmp_path))
    text, _ = p.communicate(timeout=600)
    assert p.returncode == 1 and f"RunDirectoryError: out_dir {out} already holds a run" in text, text


def test_the_console_scripts_print_pgpe_rls_warnings_as_one_line(monkeypatch):
    """pgpe-train and the recipes (quiet_libraries): a warning of pgpe_rl is one line, category and
    message; before session 42 it came with the file, line and the source line that raised it.
    Another package's warning keeps Python's form."""
    import warnings

    import pgpe_rl.train as train_module
    from pgpe_rl.train import quiet_libraries

    monkeypatch.setattr(warnings, "formatwarning", warnings.formatwarning)  # restored after the test
    quiet_libraries()
    quiet_libraries()  # idempotent: one wrapper
    ours = warnings.formatwarning("logger.video_every=25: no video", RuntimeWarning, train_module.__file__, 867,
                                  "log_mean_policy_video(run, logger, step)")
    assert ours == "RuntimeWarning: logger.video_every=25: no video\n"
    theirs = warnings.formatwarning("deprecated", DeprecationWarning, warnings.__file__, 3, "x = 1")
    assert theirs.startswith(warnings.__file__ + ":3: DeprecationWarning: deprecated") and "x = 1" in theirs
