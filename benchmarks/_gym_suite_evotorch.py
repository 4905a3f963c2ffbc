"""One (task, seed, centre lr) of evotorch's PGPE for benchmarks/gym_suite.py, run in the peers' venv.

    .venv-peers/bin/python benchmarks/_gym_suite_evotorch.py --unit '<JSON spec from gym_suite.py>'

Prints the unit's result as JSON on its last stdout line. evotorch is imported here only (never by
pgpe_rl or gym_suite.py, never vendored). The episodes, the policy a = clip(Θᵀ[s̃; 1]), the running
normaliser, the evaluation grid and the counts are gym_suite.py's (``run_numpy_method``), the
same as for its ARS V2-t; evotorch's ``PGPE`` only proposes Θ and updates its distribution:
defaults (ClipUp, centred ranking, symmetric sampling, stdev_max_change 0.2), popsize P,
stdev_learning_rate 0.1, radius_init 0.27, centre 0. Each ``searcher.step()`` samples P
solutions, evaluates them (P training episodes) and updates, so after k steps k·P episodes are used.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]  # benchmarks/mujoco.py shadows mujoco

STDEV_LEARNING_RATE = 0.1
RADIUS_INIT = 0.27


def _suite():
    spec = importlib.util.spec_from_file_location("gym_suite", _HERE / "gym_suite.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["gym_suite"] = mod
    spec.loader.exec_module(mod)
    return mod


def run(spec: dict) -> dict:
    import numpy as np
    import torch
    from evotorch import Problem
    from evotorch.algorithms import PGPE

    torch.set_num_threads(1)
    torch.manual_seed(spec["seed"])
    suite = _suite()

    def searcher(objective, after_step, iters, shape):
        it = [0]

        def fitness(x: torch.Tensor) -> torch.Tensor:
            thetas = x.detach().cpu().numpy().astype(np.float64).reshape(-1, *shape)
            return torch.as_tensor(objective(thetas, it[0]), dtype=x.dtype)

        d = int(np.prod(shape))
        problem = Problem("max", fitness, solution_length=d, vectorized=True, dtype=torch.float64,
                          initial_bounds=(-1e-5, 1e-5), seed=spec["seed"])
        pgpe = PGPE(problem, popsize=spec["task"]["population"], center_learning_rate=spec["lr"],
                    stdev_learning_rate=STDEV_LEARNING_RATE, radius_init=RADIUS_INIT, center_init=torch.zeros(d, dtype=torch.float64))
        for j in range(iters):
            it[0] = j
            pgpe.step()
            after_step(pgpe.status["center"].detach().cpu().numpy().astype(np.float64).reshape(shape), j)

    out = suite.run_numpy_method(spec, searcher)
    import evotorch

    out["evotorch_version"] = evotorch.__version__
    out["hyper"] = {"center_learning_rate": spec["lr"], "stdev_learning_rate": STDEV_LEARNING_RATE, "radius_init": RADIUS_INIT}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--unit", required=False, help="the unit's JSON spec (written by gym_suite.py)")
    a = p.parse_args()
    if a.unit is None:
        p.error("--unit is required (gym_suite.py starts this script)")
    print(json.dumps(run(json.loads(a.unit))))


if __name__ == "__main__":
    main()
