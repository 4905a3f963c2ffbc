"""Your own TorchRL env from the CLI (``env=torchrl env.make=<module>:<function>``).

The function is an env factory, the same contract as :class:`pgpe_rl.collectors.EpisodeCollector`'s:
``make(num_envs)`` (or ``make(num_envs, first_index=i)``) returns a TorchRL ``EnvBase`` of batch
``[num_envs]``, one slot per episode, with a flat float ``"observation"`` and a continuous
``"action"``. Its episodes may end early (``done`` per slot). ``first_index`` is the index of the
first slot's episode; a factory that takes it can run on ``collector.workers=K`` processes (each
worker builds E/K slots), one that does not runs in this process only.

The module is imported by name; a module next to where ``pgpe-train`` is started (the working
directory) is found too.
"""

from __future__ import annotations

import importlib
import inspect
import os
import sys
from typing import Any, Callable

__all__ = ["EnvFactoryError", "check_env_factory", "import_module_here", "load_env_factory", "make_factory_env"]


class EnvFactoryError(ValueError):
    """An ``env.make`` that does not name an importable env factory, or whose env pgpe_rl cannot drive."""


def import_module_here(module_name: str) -> Any:
    """``importlib.import_module(module_name)``, and where the module is not found on ``sys.path``,
    again with the working directory put first on it: a module beside where ``pgpe-train`` was
    started (a console script's ``sys.path`` does not hold the working directory; Hydra keeps it).
    Raises the ``ModuleNotFoundError`` of the last try."""
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        if err.name != module_name.split(".")[0] or os.getcwd() in sys.path:
            raise  # the module itself was found, and a module it imports was not; or cwd was looked in
        sys.path.insert(0, os.getcwd())
        return importlib.import_module(module_name)


def load_env_factory(path: str, *, field: str = "env.make") -> Callable[..., Any]:
    """The callable named by ``'package.module:function'`` (or ``'package.module.function'``)."""
    if not isinstance(path, str) or not path.strip():
        raise EnvFactoryError(f"{field} must name an env factory as 'module:function'; got {path!r}")
    module_name, sep, attr = path.partition(":")
    if not sep:
        module_name, _, attr = path.rpartition(".")
    if not module_name or not attr:
        raise EnvFactoryError(f"{field}={path!r} must name an env factory as 'module:function'")
    try:
        module = import_module_here(module_name)
    except ModuleNotFoundError as err:
        hint = ""
        if err.name == module_name.split(".")[0]:
            hint = (f"; it is looked for on sys.path and in the working directory {os.getcwd()}: start from the "
                    "directory that holds it, or add that directory to PYTHONPATH")
        raise EnvFactoryError(f"{field}={path!r}: cannot import {module_name!r} ({err}){hint}") from None
    try:
        fn = getattr(module, attr)
    except AttributeError:
        raise EnvFactoryError(f"{field}={path!r}: module {module_name!r} has no attribute {attr!r}") from None
    if not callable(fn):
        raise EnvFactoryError(f"{field}={path!r} is a {type(fn).__name__}, not a callable env factory")
    return fn


def takes_first_index(fn: Callable[..., Any]) -> bool:
    """Whether ``fn`` accepts ``first_index=`` (then it can build a worker's share of the slots).

    A class is judged by its ``__init__``: TorchRL's ``EnvBase`` metaclass has a ``__call__(*args,
    **kwargs)`` that would accept any keyword and hand it to an ``__init__`` that may not."""
    try:
        params = inspect.signature(fn.__init__ if inspect.isclass(fn) else fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.name == "first_index" or p.kind is inspect.Parameter.VAR_KEYWORD for p in params)


def make_factory_env(path: str, num_envs: int, first_index: int = 0, *, field: str = "env.make", **kwargs: Any):
    """``make(num_envs[, first_index=...], **kwargs)`` for the factory ``path`` names, checked to be
    a TorchRL ``EnvBase`` of batch ``[num_envs]``."""
    from torchrl.envs import EnvBase

    fn = load_env_factory(path, field=field)
    if kwargs:
        try:
            inspect.signature(fn).bind(num_envs, **kwargs)
        except TypeError as err:
            raise EnvFactoryError(f"{field}={path!r} does not take the keywords {kwargs} (env.kwargs): {err}") from None
        except ValueError:
            pass  # no signature to check: the call says
    with_index = takes_first_index(fn)
    if first_index and not with_index:
        raise EnvFactoryError(
            f"{field}={path!r} takes no first_index: a worker process builds its share of the slots with "
            "make(num_envs, first_index=i); add the argument, or run with collector.workers=1"
        )
    call = f"make({num_envs}{', first_index=' + str(first_index) if with_index else ''}{''.join(f', {k}={v!r}' for k, v in kwargs.items())})"
    try:
        env = fn(num_envs, first_index=first_index, **kwargs) if with_index else fn(num_envs, **kwargs)
    except Exception as err:  # the user's code: say which call of which field failed, keep the traceback
        raise EnvFactoryError(
            f"{field}={path!r}: {call} raised {type(err).__name__}: {err} (an env factory is called as "
            "make(num_envs[, first_index=i], **env.kwargs) and returns a TorchRL EnvBase of batch [num_envs])"
        ) from err
    if not isinstance(env, EnvBase):
        raise EnvFactoryError(f"{field}={path!r} returned a {type(env).__name__}, not a TorchRL EnvBase")
    if tuple(env.batch_size) != (num_envs,):
        raise EnvFactoryError(
            f"{field}={path!r}: make({num_envs}) returned an env of batch {tuple(env.batch_size)}; it must be "
            f"[{num_envs}] (one slot per episode; torchrl.envs.SerialEnv({num_envs}, make_one) batches an env "
            "of one episode at a time)"
        )
    return env


def check_env_factory(path: str, *, field: str = "env.make", workers: int = 1, **kwargs: Any) -> None:
    """Build one env of one slot and check what pgpe_rl needs of it (for a config check, before
    anything is written): a continuous ``"action"`` and a flat ``"observation"``."""
    from pgpe_rl.collectors.torchrl_collect import _action_dim, _observation_dim

    fn = load_env_factory(path, field=field)
    if workers > 1 and not takes_first_index(fn):
        raise EnvFactoryError(
            f"{field}={path!r} takes no first_index, which collector.workers={workers} needs "
            "(make(num_envs, first_index=i) builds a worker's share of the slots)"
        )
    env = make_factory_env(path, 1, field=field, **kwargs)
    try:
        spec = env.full_action_spec
        if "action" not in spec.keys():
            raise EnvFactoryError(f"{field}={path!r}: the env has no 'action' entry (it has {list(spec.keys(True, True))})")
        dtype = spec["action"].dtype
        if dtype is None or not dtype.is_floating_point:
            raise EnvFactoryError(
                f"{field}={path!r}: the env's action is {dtype} ({type(spec['action']).__name__}); pgpe_rl's "
                "policies are continuous (a = Θᵀφ(s)) and need a floating action"
            )
        try:
            _action_dim(env)
            _observation_dim(env)
        except ValueError as err:
            raise EnvFactoryError(f"{field}={path!r}: {err}") from None
    finally:
        if not env.is_closed:  # a SerialEnv never started is closed already: close() would raise
            env.close()
