"""Policies as TensorDict modules (``docs/DESIGN.md``): the linear deterministic policy of PGPE
with one θ per parallel episode (and a small MLP with one weight vector per episode), the
θ-table around them that TorchRL's collectors call (:class:`EpisodePolicy`), and the Gaussian
policy of the REINFORCE family."""

from __future__ import annotations

from pgpe_rl.policies.episode import EpisodePolicy
from pgpe_rl.policies.gaussian import GaussianPolicy
from pgpe_rl.policies.linear import LinearPolicy
from pgpe_rl.policies.mlp import MLPPolicy

__all__ = ["EpisodePolicy", "GaussianPolicy", "LinearPolicy", "MLPPolicy"]
