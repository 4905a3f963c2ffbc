"""TorchRL loss modules over the estimators: the PGPE family and the REINFORCE family."""

from __future__ import annotations

from pgpe_rl.objectives.pgpe import PGPELoss
from pgpe_rl.objectives.reinforce import GaussianReinforceLoss

__all__ = ["GaussianReinforceLoss", "PGPELoss"]
