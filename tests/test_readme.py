"""The README's code blocks, run as a reader would: what it says runs keeps running.

- ``python`` blocks are executed as written, each in a fresh namespace.
- Every command of a ``bash`` block is checked for what can be checked without running a long
  job: ``pip install`` names only extras that ``pyproject.toml`` defines; a ``pgpe-train`` line's
  overrides compose with the packaged Hydra configs (launcher and ``hydra.*`` overrides
  included) and pass :func:`pgpe_rl.config.validate`; a recipe line's overrides compose with its
  experiment schema (``--cfg job``); any other command must be a known one. The main job itself
  runs in ``tests/training`` (``test_train.py``) and the recipes' quick versions in
  ``tests/experiments/test_recipes.py``.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import tomllib

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(REPO, "README.md")


def _blocks(lang: str) -> list[str]:
    with open(README, encoding="utf-8") as f:
        text = f.read()
    return re.findall(rf"^```{lang}\n(.*?)^```", text, flags=re.S | re.M)


def _commands() -> list[str]:
    out = []
    for block in _blocks("bash"):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].strip()
            if line and not line.startswith("#"):
                out.extend(part.strip() for part in line.split("&&"))
    return out


PY_BLOCKS = _blocks("python")
COMMANDS = _commands()


def test_the_readme_has_code_blocks():
    assert len(PY_BLOCKS) >= 1 and len(COMMANDS) >= 10


@pytest.mark.parametrize("i", range(len(PY_BLOCKS)))
def test_python_block_runs_as_written(i, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    exec(compile(PY_BLOCKS[i], f"README.md python block {i}", "exec"), {"__name__": "__readme__"})


def _extras() -> set[str]:
    with open(os.path.join(REPO, "pyproject.toml"), "rb") as f:
        return set(tomllib.load(f)["project"]["optional-dependencies"])


def _pgpe_train_overrides(args: list[str]) -> tuple[list[str], list[str]]:
    """(job overrides, hydra overrides) of a ``pgpe-train`` line; a sweep takes its first value."""
    job, hydra_args = [], []
    for a in args:
        if a in ("-m", "--multirun"):
            continue
        assert "=" in a, f"not a Hydra override: {a}"
        key, value = a.split("=", 1)
        if "," in value and not value.startswith("["):
            value = value.split(",")[0]
        (hydra_args if key.startswith(("hydra.", "hydra/")) else job).append(f"{key}={value}")
    return job, hydra_args


@pytest.mark.parametrize("cmd", COMMANDS)
def test_command_is_valid(cmd):
    words = shlex.split(cmd.replace("<p>", "partition"))
    if words[:2] == ["pip", "install"]:
        for spec in words[2:]:
            m = re.fullmatch(r"\.(?:\[(.*)\])?", spec)
            if m and m.group(1):
                missing = set(m.group(1).split(",")) - _extras()
                assert not missing, f"{cmd}: extras {missing} are not in pyproject.toml"
        assert "-c" in words and "constraints.txt" in words, f"{cmd}: installs without the constraints file"
        return
    if words[0] == "pgpe-train":
        from hydra import compose, initialize_config_module

        from pgpe_rl.config import register_configs, validate

        job, hydra_args = _pgpe_train_overrides(words[1:])
        resume = [o for o in job if o.startswith("resume=")]
        job = [o for o in job if not o.startswith("resume=")]  # its run directory is the reader's
        register_configs()
        with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
            cfg = compose("config", overrides=job + hydra_args, return_hydra_config=bool(hydra_args))
        cfg = {k: v for k, v in cfg.items() if k != "hydra"} if hydra_args else cfg
        from omegaconf import OmegaConf

        validate(OmegaConf.create(cfg) if isinstance(cfg, dict) else cfg)
        assert all(r.startswith("resume=outputs/") for r in resume)
        if resume:  # what pgpe-train allows beside resume=<dir> (the rest it refuses)
            from pgpe_rl.train import resume_overrides

            resume_overrides(job)
        return
    if words[0] == "python" and words[1].startswith("recipes/"):
        script = os.path.join(REPO, words[1])
        assert os.path.exists(script), cmd
        if words[1].endswith("reproduce_all.py"):
            return  # argparse, not Hydra: its --help is checked in tests/experiments
        proc = subprocess.run([sys.executable, script, *words[2:], "--cfg", "job"], cwd=REPO,
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
        return
    if words[0] == "pgpe-eval":  # its arguments parse (the run directory is the reader's own)
        from pgpe_rl.learned import parser

        args = parser().parse_args(words[1:])
        assert args.run.startswith("outputs/"), cmd
        return
    known = {("python", "-m", "pytest"), ("tensorboard", "--logdir", "outputs")}
    assert tuple(words) in known, f"a README command this test does not know how to check: {cmd}"


def test_training_section_lists_every_env_config():
    """The Training section's ``env=`` list names every config of the ``env`` group, no more."""
    with open(README, encoding="utf-8") as f:
        text = f.read()
    listed = re.search(r"`env=` \((.*?)\),", text, flags=re.S)
    assert listed, "the Training section's `env=` (...) list is missing"
    names = set(re.findall(r"`(\w+)`", listed.group(1)))
    shipped = {f[:-5] for f in os.listdir(os.path.join(REPO, "configs", "env")) if f.endswith(".yaml")}
    assert names == shipped, f"README lists {sorted(names)}; configs/env has {sorted(shipped)}"


def test_run_directories_in_the_docs_are_named_as_pgpe_train_names_them():
    """``outputs/<date>/<time>_<algo.name>_<env.name>`` (configs/config.yaml's hydra.run.dir) in the
    README, docs/ and the docstrings: each names an algo's ``name`` and an env's ``name``. The
    docstring of pgpe_rl.learned had ``..._iw_pgpe_ob_plus_gym`` (the config file, not the run's
    name) until session 42."""
    import glob

    names = {}
    for group in ("algo", "env"):
        names[group] = set()
        for path in glob.glob(os.path.join(REPO, "configs", group, "*.yaml")):
            with open(path, encoding="utf-8") as f:
                names[group] |= set(re.findall(r"^\s*name:\s*([^\s#]+)", f.read(), flags=re.M))
    files = [README, *glob.glob(os.path.join(REPO, "docs", "*.md")),
             *glob.glob(os.path.join(REPO, "pgpe_rl", "**", "*.py"), recursive=True)]
    pattern = re.compile(r"outputs/\d{4}-\d{2}-\d{2}/\d{2}-\d{2}-\d{2}_([^\s/`'\"]+)")
    seen = 0
    for path in files:
        with open(path, encoding="utf-8") as f:
            for tail in pattern.findall(f.read()):
                seen += 1
                ok = any(tail == f"{a}_{e}" for a in names["algo"] for e in names["env"])
                assert ok, f"{os.path.relpath(path, REPO)}: a run directory ..._{tail} is not <algo.name>_<env.name>"
    assert seen >= 3
