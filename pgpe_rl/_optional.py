"""Optional packages: import them, or fail saying which extra of pgpe_rl installs them."""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

__all__ = ["OPTIONAL", "check_launcher", "install_hint", "missing", "require"]

# module -> (the extra that installs it, what pgpe_rl uses it for)
OPTIONAL: dict[str, tuple[str, str]] = {
    "gymnasium": ("gym", "Gymnasium tasks (env=gym, env=gym_pendulum)"),
    "ray": ("ray", "collection by Ray actors (collector=ray)"),
    "hydra_plugins.hydra_joblib_launcher": ("launchers", "hydra/launcher=joblib"),
    "hydra_plugins.hydra_submitit_launcher": ("launchers", "hydra/launcher=slurm"),
}


def install_hint(module: str) -> str:
    extra, what = OPTIONAL[module]
    return f"{what} needs the optional package '{module.split('.')[-1]}': pip install -c constraints.txt 'pgpe_rl[{extra}]'"


def missing(module: str) -> bool:
    """Whether ``module`` cannot be imported (without importing it)."""
    try:
        return importlib.util.find_spec(module) is None
    except ModuleNotFoundError:  # a missing parent package
        return True


def require(module: str) -> ModuleType:
    """``import module``, or :class:`ModuleNotFoundError` with the pip command that installs it."""
    if missing(module):
        raise ModuleNotFoundError(install_hint(module), name=module)
    return importlib.import_module(module)


# hydra/launcher=<name> on the command line -> the plugin that provides it
_LAUNCHERS = {
    "joblib": "hydra_plugins.hydra_joblib_launcher",
    "slurm": "hydra_plugins.hydra_submitit_launcher",  # configs/hydra/launcher/slurm.yaml
    "submitit_slurm": "hydra_plugins.hydra_submitit_launcher",
    "submitit_local": "hydra_plugins.hydra_submitit_launcher",
}


def check_launcher(argv: list[str]) -> None:
    """Before Hydra composes: a ``hydra/launcher=`` whose plugin is missing fails with the pip
    command (Hydra alone says only that the config ``hydra/launcher/<name>`` is not found)."""
    for arg in argv:
        key, _, name = arg.partition("=")
        if key.lstrip("+~") == "hydra/launcher" and name in _LAUNCHERS and missing(_LAUNCHERS[name]):
            raise ModuleNotFoundError(install_hint(_LAUNCHERS[name]), name=_LAUNCHERS[name])
