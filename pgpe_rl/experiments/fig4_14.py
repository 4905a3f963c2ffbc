"""Figs 4.14–4.15 (§4.3.3, "Reaching Task with All Degrees of Freedom"): the four methods of
Fig 4.9 and Truncated IW-PGPE-OB (w ← min{w, 2}, only the last 5 iterations reused) on the 9-DoF
reach (the 4-DoF target), 400 iterations.

Writes ``fig4_14.csv`` / ``fig4_14.png`` (Fig 4.14: average expected return over 10 trials
against iterations, mean ± se) and ``fig4_14_filmstrip.png`` (Fig 4.15: a typical episode of the
Truncated IW-PGPE-OB policy at iteration 400). Shared choices: ``reaching.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig

from pgpe_rl.experiments.reach_report import reach_report
from pgpe_rl.experiments.reaching import (  # check_config: the recipe's checks (check_recipe_config)
    QUICK_FIXES,
    ReachingConfig,
    check_config,
    learned_policy_film,
    train_and_report,
)

__all__ = ["Fig414Config", "run"]


@dataclass
class Fig414Config(ReachingConfig):
    pass


def run(cfg: DictConfig, out: str) -> dict[str, Any]:
    size, runs, headline = train_and_report(cfg, out, "fig4_14", "Fig 4.14: reaching with all 9 DoF")
    # does the learned policy reach? every method at iterations 20, 50 and the end
    headline["reach"] = reach_report(cfg, out, size, runs, "fig4_14", "Fig 4.14")
    film = learned_policy_film(cfg, size, runs[cfg.film_method], f"{out}/fig4_14_filmstrip.png", "Fig 4.15")
    headline["filmstrip"] = film["summary"]
    return headline
