"""What every experiment shares: output files, timing, the Hydra entry point, toy-task returns."""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf, open_dict

__all__ = ["recipe_main", "write_csv", "save_figure", "toy_returns", "experiment_figure", "compose_train_config"]


def write_csv(path: str, rows: Sequence[dict[str, Any]]) -> None:
    """Rows of dicts with the same keys, as CSV (floats with repr precision)."""
    if not rows:
        raise ValueError(f"no rows to write to {path}")
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(float(v)) if isinstance(v, float) else v) for k, v in r.items()})


def experiment_figure(ncols: int = 1, nrows: int = 1, size: tuple[float, float] = (5.0, 3.6)):
    """A matplotlib figure (Agg) with a grid of axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(nrows, ncols, figsize=(size[0] * ncols, size[1] * nrows), squeeze=False)
    return fig, axes


def save_figure(fig, path: str) -> None:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def toy_returns(theta: torch.Tensor, horizon: int, gamma: float, seed: int) -> torch.Tensor:
    """Discounted returns of the toy task (§3.4.1) for θ ``[*B, N, 1]``: one batched rollout of
    prod(B)·N episodes through the collector. Returns ``[*B, N]`` in θ's dtype.

    ``seed`` seeds the env and must not be the seed of the generator that drew θ: both would
    draw the same normals, making the initial states θ's noise (use
    :func:`pgpe_rl._seeding.derive_seed` for one stream each)."""
    from pgpe_rl.collectors import collect_linear
    from pgpe_rl.envs import IdentityFeatures, ToyEnv

    n_eps = theta[..., 0].numel()
    env = ToyEnv(n_eps, dtype=theta.dtype, seed=seed)
    return collect_linear(env, IdentityFeatures(1), theta, horizon=horizon, gamma=gamma).returns


#: A recipe's sizes: counts of runs, episodes, iterations, samples, ... (each must be ≥ 1).
COUNT_KEYS = frozenset({
    "iterations", "horizon", "episodes", "runs", "trials", "n_samples", "eval_episodes", "true_samples", "eval_every",
    "probes", "seeds", "repetitions", "repeats", "reference_episodes", "grid_episodes", "final_episodes", "bootstrap",
    "bins", "frame_width", "frame_height",
})


def check_recipe_config(cfg: DictConfig, module: Any = None) -> None:
    """The values Hydra's schema cannot check, before the recipe runs: every size (``COUNT_KEYS``)
    ≥ 1, and each of ``methods`` a name of the recipe module's table of methods (``METHODS`` or
    ``TOY_METHODS``, where it has one; the recipes over training configs check the algo names
    themselves). Before session 41 ``runs=0`` failed deep inside ("num_envs must be a positive
    int") and an unknown method with a bare ``KeyError``.

    Raises:
        ValueError: naming the key and the value.
    """
    for key in sorted(COUNT_KEYS & set(cfg.keys())):
        value = cfg[key]
        if isinstance(value, int) and not isinstance(value, bool) and value < 1:
            raise ValueError(f"{key}={value!r}: must be ≥ 1")
    table = next((getattr(module, name) for name in ("METHODS", "TOY_METHODS") if hasattr(module, name)), None)
    if table is not None and "methods" in cfg:
        unknown = [m for m in cfg.methods if m not in table]
        if unknown:
            raise ValueError(f"methods={list(cfg.methods)!r}: {', '.join(map(repr, unknown))} is not a method of this recipe; "
                             f"it knows {', '.join(map(repr, table))}")
        if not cfg.methods:
            raise ValueError("methods=[]: name at least one method")
    own = getattr(module, "check_config", None)  # a recipe's own checks (the reach recipes')
    if own is not None:
        own(cfg)


def check_quick_overrides(cfg: DictConfig, module: Any, overrides: Sequence[str], experiment_id: str) -> None:
    """``quick=true`` runs the recipe's smoke sizes (its module's ``QUICK_FIXES``): a size given
    beside it on the command line would not be used, so it is refused, naming it. Before session
    41 ``fig4_4 quick=true seeds=3`` ran the 20 smoke seeds and saved ``seeds: 3``."""
    fixed = set(getattr(module, "QUICK_FIXES", ()))
    if not cfg.quick or not fixed:
        return
    given = [o for o in overrides if o.lstrip("+~").split("=", 1)[0] in fixed]
    if given:
        raise ValueError(
            f"quick=true runs {experiment_id}'s smoke sizes ({', '.join(sorted(fixed))} fixed): {' '.join(given)} would not "
            "be used; drop quick=true to set them"
        )


_RECIPE_MODULES: dict[str, Any] = {}


class RecipeFirst(Callback):
    """The Hydra callback of the recipes (``hydra.callbacks`` in ``configs/experiment/_recipe.yaml``):
    a recipe's sizes, methods and quick overrides are checked before Hydra makes its run directory,
    so a refusal leaves nothing behind; and ``out_dir=<dir>`` is the run's one directory (Hydra's
    ``.hydra/`` goes there too; before session 42 it went to a second directory under ``outputs/``),
    as for pgpe-train."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        from omegaconf import read_write

        from pgpe_rl.train import _job_config, _refuse

        experiment_id = str(config.hydra.job.config_name).rsplit("/", 1)[-1]
        job = _job_config(config)
        module = _RECIPE_MODULES.get(experiment_id)
        try:
            check_recipe_config(job, module)
            check_quick_overrides(job, module, list(config.hydra.overrides.task), experiment_id)
        except ValueError as err:
            _refuse(err)  # as pgpe-train refuses a config: the error, "Nothing was written", exit 1
        if job.get("out_dir"):
            with read_write(config.hydra), open_dict(config.hydra):
                config.hydra.run.dir = str(job.out_dir)


def recipe_main(experiment_id: str, schema: type, run: Callable[[DictConfig, str], dict[str, Any]]) -> Callable[[], None]:
    """The Hydra app of a recipe: primary config ``configs/experiment/<id>.yaml`` (its defaults:
    ``/<id>_schema``, ``_recipe``), typed by the dataclass ``schema``;
    ``run(cfg, out_dir)`` writes ``<id>.csv`` and ``<id>.png`` and returns headline numbers,
    which are written with the wall time to ``<id>.json``. Its config is checked first
    (:class:`RecipeFirst`)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=f"{experiment_id}_schema", node=schema)
    if not OmegaConf.has_resolver("pgpe_rl_recipe_id"):  # _recipe.yaml's hydra.job.name: experiment/<id> -> <id>
        OmegaConf.register_new_resolver("pgpe_rl_recipe_id", lambda name: str(name).rsplit("/", 1)[-1])
    module = sys.modules.get(run.__module__)
    _RECIPE_MODULES[experiment_id] = module

    def main() -> None:
        import hydra

        from pgpe_rl.train import quiet_libraries

        quiet_libraries()
        @hydra.main(config_path="pkg://pgpe_rl.configs", config_name=f"experiment/{experiment_id}", version_base="1.3")
        def _app(cfg: DictConfig) -> None:
            from hydra.core.hydra_config import HydraConfig
            from hydra.types import RunMode

            if HydraConfig.get().mode == RunMode.MULTIRUN:  # RecipeFirst.on_run_start checked a single run
                try:
                    check_recipe_config(cfg, module)
                    check_quick_overrides(cfg, module, HydraConfig.get().overrides.task, experiment_id)
                except ValueError as err:  # in the job, whose directory exists by now
                    sys.stderr.write(f"ValueError: {err}\n")
                    raise SystemExit(1) from None
            out = cfg.out_dir or HydraConfig.get().runtime.output_dir
            os.makedirs(out, exist_ok=True)
            t0 = time.perf_counter()
            try:
                headline = run(cfg, out)
            except KeyboardInterrupt:  # as pgpe-train: a few lines, not a traceback, and status 130
                sys.stderr.write(f"\n{experiment_id}: interrupted; {out} holds an unfinished run (no {experiment_id}.json). "
                                 "The same command again starts its runs over\n")
                raise SystemExit(130) from None
            wall = time.perf_counter() - t0
            summary = {"id": experiment_id, "quick": bool(cfg.quick), "wall_time_s": round(wall, 2), **(headline or {})}
            with open(os.path.join(out, f"{experiment_id}.json"), "w") as f:
                json.dump(summary, f, indent=2, default=float)
            with open(os.path.join(out, f"{experiment_id}.yaml"), "w") as f:
                fixed = getattr(module, "QUICK_FIXES", ())
                if cfg.quick and fixed:  # the file says which of its values the run did not use
                    f.write(f"# quick=true: {', '.join(fixed)} were the recipe's smoke sizes, not the values below\n")
                f.write(OmegaConf.to_yaml(cfg))
            print(f"{experiment_id}: {wall:.1f} s; wrote {out}/{experiment_id}.csv, .png, .json")

        _app()

    return main


def check_train_overrides(field: str, own: Sequence[str], extra: Sequence[str],
                          compose: Callable[[list[str]], DictConfig]) -> DictConfig:
    """A recipe's pass-through training overrides ``extra`` (its ``field``: ``overrides``,
    ``train_overrides``) before anything runs: each must be a Hydra override of a key the recipe
    does not set itself (``own``, the overrides it passes; ``trials=5`` there trained 5 trials
    while the recipe's standard errors and titles used its own 2), and the composed config must
    validate (before session 44 a bad value failed after the output directory existed, as a
    traceback; an outside probe).

    Returns:
        The composed training config (``own`` then ``extra``).

    Raises:
        ValueError: naming ``field`` and the key.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    from pgpe_rl.config import validate

    parser = OverridesParser.create()
    try:
        parsed = parser.parse_overrides([str(o) for o in extra])
    except Exception as err:  # hydra's OverrideParseException
        raise ValueError(f"{field}={list(extra)!r}: not Hydra overrides ({err})") from None
    mine = {o.key_or_group for o in parser.parse_overrides([str(o) for o in own])}
    clash = [o.key_or_group for o in parsed if o.key_or_group in mine]
    if clash:
        raise ValueError(f"{field}={list(extra)!r}: {', '.join(clash)} is set by the recipe itself (from its own keys, "
                         "e.g. trials, episodes, iterations, methods, seed); set the recipe's key instead")
    try:
        composed = compose([*own, *extra])
        validate(composed)
    except Exception as err:  # ConfigError, or Hydra's composition error for a key the config lacks
        raise ValueError(f"{field}={list(extra)!r}: {type(err).__name__}: {err}") from None
    return composed


def start_over(run_dir: str) -> None:
    """Empty a recipe's own method run directory ``<out>/runs/<method>`` before the method trains
    again: a rerun of the recipe into the same ``out_dir`` (``recipes/reproduce_all.py --skip-done``
    after a Ctrl-C, or the same command twice) regenerates its runs, as it regenerates its CSV and
    figures. Before session 44 the run refused a directory holding the earlier run's checkpoints
    (``RunDirectoryError``, pointing at a ``resume=`` the recipes do not take). A directory that
    another process holds (its run lock) is left alone, and the error says so."""
    import shutil

    from pgpe_rl.train import RUN_LOCK, claim_run_dir, release_run_dir

    if not os.path.isdir(run_dir) or not os.listdir(run_dir):
        return
    claim_run_dir(run_dir)  # refuses a directory a live process holds
    try:
        for name in os.listdir(run_dir):
            if name == RUN_LOCK:
                continue
            path = os.path.join(run_dir, name)
            if os.path.isdir(path) and not os.path.islink(path):
                shutil.rmtree(path)
            else:
                os.unlink(path)
    finally:
        release_run_dir(run_dir)


def compose_train_config(*overrides: str) -> DictConfig:
    """The training config ``configs/config.yaml`` with Hydra overrides (``"algo=r3"``,
    ``"trials=10"``, ...), composed as ``pgpe-train`` would (``hydra:`` removed), for a recipe
    that calls :func:`pgpe_rl.train.train` once per method.

    Works inside a recipe's Hydra app (whose search path already holds ``pkg://pgpe_rl.configs``)
    and outside one (tests, notebooks).
    """
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from pgpe_rl.config import register_configs

    register_configs()
    if GlobalHydra.instance().is_initialized():
        cfg = compose("config", overrides=list(overrides))
    else:
        with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
            cfg = compose("config", overrides=list(overrides))
    with open_dict(cfg):
        cfg.pop("hydra", None)
    return cfg
