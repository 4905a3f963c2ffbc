"""Pieces of the training loop (``pgpe_rl.train``): the options beyond the thesis, each small and
tested on its own (:mod:`pgpe_rl.trainers.options`)."""

from pgpe_rl.trainers.options import (
    IterationOption,
    PlateauGrowth,
    Restarts,
    ReweightedSteps,
    Stepper,
    TauBounds,
    iteration_options,
)

__all__ = [
    "Stepper",
    "IterationOption",
    "TauBounds",
    "ReweightedSteps",
    "PlateauGrowth",
    "Restarts",
    "iteration_options",
]
