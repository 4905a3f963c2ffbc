"""pgpe_rl: policy gradients with parameter-based exploration, with importance-weighted sample
reuse and optimal baselines, on TorchRL.

Subpackages (see ``docs/DESIGN.md``): ``estimators`` (pure math), ``distributions`` (the
hyper-policy), ``objectives`` (TorchRL loss modules), ``envs``, ``policies``, ``collectors``,
``data``.
"""

from __future__ import annotations

__version__ = "0.1.0"
__all__ = ["__version__"]
