"""TorchRL loss modules over the estimators: the PGPE family and the REINFORCE family, the
episodic natural actor-critic, and the closed-form EM updater of reward-weighted regression."""

from __future__ import annotations

from pgpe_rl.objectives.nac import EpisodicNACLoss
from pgpe_rl.objectives.pgpe import PGPELoss
from pgpe_rl.objectives.reinforce import GaussianReinforceLoss
from pgpe_rl.objectives.rwr import RewardWeightedRegression

__all__ = ["EpisodicNACLoss", "GaussianReinforceLoss", "PGPELoss", "RewardWeightedRegression"]
