"""Sample efficiency side by side with the PGPE people use today: evotorch and MushroomRL.

    pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu   # first: no CUDA
    pip install -c constraints.txt -e . -r benchmarks/requirements-peers.txt
    python benchmarks/peers.py                      # both tasks, ~11 min on 2 shared cores
    python benchmarks/peers.py --task mountain_car  # ~3 min
    python benchmarks/peers.py --quick              # seconds: 2 seeds, 3 iterations, no claims
    python benchmarks/peers.py --replot A/peers.json B/peers.json   # one figure from several runs

On each task every method gets the same policy parametrisation (a linear policy a = Θᵀφ(s)),
the same N episodes per iteration, the same 1000-episode budget, the same initial η (η₀ ~ N(0, I),
drawn per seed exactly as ``pgpe_rl.train`` draws it) and the same initial τ₀ = 1, and every
episode of every method is run by our batched envs (``pgpe_rl.train.build_env``), so the task is
identical:

* **mountain car** (§4.3.2, force bound 0.3, the thesis' 12 kernels, T = 40, γ = 0.95), N = 10;
  threshold: the mean policy is at the goal from step 25 on (:data:`MOUNTAIN_CAR_THRESHOLD`).
* **reach-2dof** (§4.3.3, ``HumanoidReachEnv("reach-2dof")`` on the model ``pgpe-train`` uses,
  ``balanced``; ``--reach-model original`` gives the first reproduction's, on which IW-PGPE-OB+
  was chosen; φ(s) = s, T = 100, γ = 0.9), N = 10 (the thesis uses N = 3; evotorch's symmetric
  sampling needs an even N, and 10 matches mountain car); thresholds 3.5 (balanced) and −0.5
  (original), calibrated in :data:`REACH_THRESHOLDS`.

Methods (seeds of ours are batched as trials of one ``pgpe_rl.train.train`` call; each peer seed
is its own searcher / agent, and their episodes of one round go through the env together):

* **evotorch** ``PGPE`` with its defaults (ClipUp with max speed 2·lr, centred ranking,
  symmetric sampling, ``stdev_max_change=0.2``), ``stdev_learning_rate=0.1`` (the value of
  evotorch's documentation; it has no default) and each centre learning rate of
  :data:`EVOTORCH_LRS`; the fitness is an evotorch ``Problem`` whose vectorised function runs our
  env. evotorch evaluates a population *before* updating from it, so its centre after k updates
  has used k·N episodes; we count those (its last sampled population is evaluated but never
  used, which this count does not charge it for).
* **MushroomRL** ``PGPE`` (the per-coordinate optimal baseline of Peters & Schaal) with
  ``AdaptiveOptimizer(eps)`` for each eps of :data:`MUSHROOM_EPS` (its step has length √eps in
  ρ-space: eps = 1 is the thesis' c = 1 of mountain car, 0.01 its c = 0.1 of the humanoid). We
  drive its ``_update(Jep, theta)`` with θ drawn from its own ``distribution.sample()`` (NumPy's
  global generator, one saved state per seed) and returns from our env, not its ``Core`` episode
  loop, so that the episodes are ours.
* **+ restarts**: each peer's best grid point (per τ₀) again, with IW-PGPE-OB+'s restart rule
  wrapped around the peer's own searcher (:class:`_PeerRestarts`: after
  :data:`PEER_RESTART_PATIENCE` iterations that beat none of the search's best, the peer's
  constructor again from a fresh centre ~ N(0, I); the best ended search is kept and returned),
  a check that our lead is not the restarts alone.
* **pgpe_rl**: PGPE-OB, IW-PGPE-OB and truncated IW-PGPE-OB with the thesis' step rule
  ε = c/‖∇ρĴ‖ (``configs/algo/{pgpe_ob,iw_pgpe_ob,truncated_iw_pgpe_ob}.yaml``, c = 1 mountain
  car, 0.1 humanoid), and IW-PGPE-OB+ (``configs/algo/iw_pgpe_ob_plus.yaml``,
  ``docs/winning.md``), chosen by ``benchmarks/ablation.py`` on seeds (base seed 1) disjoint
  from the ones reported here (base seed 0), and IW-PGPE-OB+ without its restarts.

Every peer grid point is run on the reported seeds and the best is reported (which favours the
peers: ours was chosen on other seeds). The grids (:data:`EVOTORCH_LRS`, :data:`MUSHROOM_EPS`)
are per task and bracket each peer's best: on mountain car the tuning seeds had evotorch's lr
0.05 and 2.0 and MushroomRL's eps 0.01 and 100 worse; on reach-2dof the first run's best was the
smallest value of the mountain-car grid for both peers, so the reach grid goes lower. On mountain car
the peers are also run from τ₀ = 8, the width to which IW-PGPE-OB+ widens its search on the
plateau of equal returns, with their steps scaled to it (lr·8, eps·64): a check that our lead is
not that width alone.

Measured per method over the seeds: episodes until the mean policy (θ = η, evaluated after every
update on one test episode: both tasks are deterministic) first reaches the threshold — median,
IQR and success rate within the budget, a seed that never reaches it counting as "> budget" —,
the final mean-policy return and the final expected return under p(θ|ρ) (mean of
:data:`FINAL_SAMPLES` θ per seed) as mean ± se over seeds, and wall-clock ms per iteration and
seed (every method's rounds batch all seeds in one env call; ours are one batched update too).
Outputs: a markdown table (printed, and written to ``<out>/peers.md``), the raw numbers with the
curves (``<out>/peers.json``), the learning curves (``--figure``, by default
``docs/figures/peers.png``), and the ratio ours-best / peer-best of median episodes-to-threshold
with the success rates beside it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and benchmarks/mujoco.py would
# shadow the mujoco package (which pgpe_rl's humanoid env imports): drop the folder.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from pgpe_rl.collectors import collect_linear  # noqa: E402
from pgpe_rl.config import TrainConfig, explore_start  # noqa: E402
from pgpe_rl.train import _gen, build_env, build_features, train  # noqa: E402

REPO = _HERE.parent
CONFIGS = REPO / "configs"
DTYPE = torch.float64

def _goal_by_step(step: int, horizon: int = 40, gamma: float = 0.95) -> float:
    """The return of a mountain-car episode at the goal (r = +1) from ``step`` to the end, −1
    before."""
    return sum((1.0 if t + 1 >= step else -1.0) * gamma**t for t in range(horizon))


#: mountain car: the mean policy reaches the goal by step 25 and stays: the return of an episode
#: at the goal from step 25 to 40, −Σ_{t<25} γ^(t−1) + Σ_{t=25}^{40} γ^(t−1) = −10.8907 (the
#: issue's "−10.89", rounded: taken literally, ≥ −10.89 would ask for step 24).
MOUNTAIN_CAR_THRESHOLD = _goal_by_step(25) - 1e-9
#: reach-2dof (``--calibrate-reach --reach-model M`` prints these): the hand-designed reaching
#: policies of ``HumanoidReachEnv.posture_theta`` (the closed loop holds a posture; the hand gets
#: there in about 4 steps). One rule for both models: the threshold is the return of the best
#: posture whose hand settles 5 cm or more from the target, rounded up to the next 0.5, so that
#: reaching it takes a hand held within about 5 cm.
#: ``original``: 0.53 at the posture closest to the target (gravity sags the hand 2.5 cm off),
#: 1.91 raised 0.05 rad against the sag (0.3 cm off), −0.66 and −0.83 with the hand 5.5 and
#: 5.2 cm away, −1.9 at 8 cm, −2.7 to −3.4 at 13 cm, −5.0 at 24 cm; θ ~ N(0, I) scores −8.4
#: (median) and −2.3 (99th percentile of 2000), and 0.3 % of those θ reach −0.5. The first step,
#: the same for every Θ, costs 3.85 whatever the policy.
#: ``balanced`` (decided by the rule before any comparison was run on it): 4.23 closest (2.6 cm),
#: 5.74 raised (0.3 cm), 3.20 and 2.92 at 5.5 and 5.3 cm, 1.90 at 8 cm, 0.46 to 1.07 at 13 cm,
#: −0.97 at 24 cm; θ ~ N(0, I): −0.61 (median), 4.35 (99th percentile), and 3.5 % of those θ
#: reach 3.5 (a random Θ that swings the hand past the target early scores well at γ = 0.9).
REACH_THRESHOLDS = {"original": -0.5, "balanced": 3.5}

#: the peers' grids per task (reach-2dof: per reach model), each bracketing the peer's best (the
#: best is never an end point but where the end point is the smallest step that still moves in the
#: budget): on mountain car the issue's {0.1, 0.5, 1.0}; on reach-2dof's original model the best
#: of that grid was its smallest value (0.1 for both peers on the reported seeds), so its grid goes
#: down to 0.02 / 0.01; on the balanced model the best of the original's grid was its largest
#: value (evotorch 0.5, MushroomRL 1.0, on the reported seeds), so its grid goes up to 2 / 10
EVOTORCH_LRS = {"mountain_car": (0.1, 0.5, 1.0), "reach_2dof/original": (0.02, 0.05, 0.1, 0.5),
                "reach_2dof/balanced": (0.05, 0.1, 0.5, 1.0, 2.0)}
EVOTORCH_STDEV_LR = 0.1
MUSHROOM_EPS = {"mountain_car": (0.1, 1.0, 10.0), "reach_2dof/original": (0.01, 0.03, 0.1, 1.0),
                "reach_2dof/balanced": (0.1, 1.0, 3.0, 10.0)}
FINAL_SAMPLES = {"mountain_car": 100, "reach_2dof": 20}
#: reported seeds per task (mountain car is cheap; the MuJoCo task costs ~1 min per method)
SEEDS = {"mountain_car": 40, "reach_2dof": 20}
#: initial τ of the peers: the thesis' 1 on both tasks, and on mountain car also 8, the τ to which
#: IW-PGPE-OB+ widens its search on the plateau, as a check that its lead is not just that width
PEER_TAU0 = {"mountain_car": (1.0, 8.0), "reach_2dof": (1.0,)}

#: our methods: label -> configs/algo/<name>.yaml (+ overrides)
OURS = {
    "PGPE-OB": ("pgpe_ob", {}),
    "IW-PGPE-OB": ("iw_pgpe_ob", {}),
    "Truncated IW-PGPE-OB": ("truncated_iw_pgpe_ob", {}),
    "IW-PGPE-OB+ without restarts": ("iw_pgpe_ob_plus", {"algo.restart.patience": None, "algo.restart.fresh_eta": False,
                                                         "algo.restart.keep_best": False}),
    "IW-PGPE-OB+": ("iw_pgpe_ob_plus", {}),
}
OURS_BEST = "IW-PGPE-OB+"


@dataclass(frozen=True)
class Task:
    """One benchmark task: the env config, N, the budget and the threshold."""

    name: str  # configs/env/<name>.yaml
    episodes: int  # N per iteration
    budget: int  # episodes per seed
    threshold: float
    reach_model: str | None = None  # reach tasks: env.reach_model (REACH_THRESHOLDS is per model)

    @property
    def iterations(self) -> int:
        return self.budget // self.episodes

    def env_cfg(self) -> DictConfig:
        base = OmegaConf.structured(TrainConfig).env
        cfg = OmegaConf.merge(base, OmegaConf.load(CONFIGS / "env" / f"{self.name}.yaml"))
        if self.reach_model is not None:
            cfg.reach_model = self.reach_model
        return cfg

    @property
    def grid_key(self) -> str:
        """The key of the peers' grids: the task, and for a reach task its model."""
        return self.name if self.reach_model is None else f"{self.name}/{self.reach_model}"

    def with_reach_model(self, model: str) -> Task:
        """The reach task on ``model`` with that model's threshold (:data:`REACH_THRESHOLDS`)."""
        if self.reach_model is None:
            return self
        return dataclasses.replace(self, reach_model=model, threshold=REACH_THRESHOLDS[model])


TASKS = {
    "mountain_car": Task("mountain_car", 10, 1000, MOUNTAIN_CAR_THRESHOLD),
    "reach_2dof": Task("reach_2dof", 10, 1000, REACH_THRESHOLDS["balanced"], "balanced"),
}


class Evaluator:
    """Returns of θ under the task's env (our batched envs), one episode per θ."""

    def __init__(self, task: Task):
        self.task = task
        self.cfg = task.env_cfg()
        self._envs: dict[int, object] = {}
        self.features = build_features(self.cfg, self._env(1))
        self.dim = int(self.features.out_features) * int(self._env(1).full_action_spec["action"].shape[-1])

    def _env(self, n: int):
        if n not in self._envs:
            self._envs[n] = build_env(self.cfg, n)
        return self._envs[n]

    @torch.no_grad()
    def returns(self, theta: torch.Tensor, seed: int = 0) -> torch.Tensor:
        """``theta [*S, d]`` → discounted returns ``[*S]`` (float64)."""
        shape = theta.shape[:-1]
        flat = theta.reshape(-1, theta.shape[-1]).to(DTYPE)
        env = self._env(flat.shape[0])
        env.set_seed(seed)
        r = collect_linear(env, self.features, flat, horizon=self.cfg.horizon, gamma=self.cfg.gamma).returns
        return r.reshape(shape)


@dataclass
class Result:
    """One method (one grid point) over all seeds."""

    label: str
    group: str  # "peer" | "ours"
    setting: str  # e.g. "lr=0.5"
    episodes: torch.Tensor  # [I+1] episodes used by the mean policy at each evaluation
    curve: torch.Tensor  # [I+1, S] mean-policy return after each update
    final_expected: torch.Tensor  # [S]
    wall_s: float
    iterations: int
    seeds: int
    extra: dict = field(default_factory=dict)

    def to_threshold(self, threshold: float) -> torch.Tensor:
        """[S] episodes until the mean policy first reaches the threshold (inf: never)."""
        hit = self.curve >= threshold
        first = hit.to(torch.int64).argmax(0)
        eps = self.episodes.to(DTYPE)[first]
        return torch.where(hit.any(0), eps, torch.full_like(eps, math.inf))

    def ms_per_iteration(self) -> float:
        return 1000.0 * self.wall_s / (self.iterations * self.seeds)


# ------------------------------------------------------------------------------- statistics
def quantile(x: torch.Tensor, q: float) -> float:
    """Linear-interpolation quantile where inf (never reached) sorts last; inf if it touches one."""
    v = np.sort(x.numpy())
    pos = q * (len(v) - 1)
    lo, hi = int(math.floor(pos)), int(math.ceil(pos))
    if not (np.isfinite(v[lo]) and np.isfinite(v[hi])):
        return math.inf
    return float(v[lo] + (pos - lo) * (v[hi] - v[lo]))


def mean_se(x: torch.Tensor) -> tuple[float, float]:
    x = x.to(DTYPE)
    return x.mean().item(), (x.std() / math.sqrt(len(x))).item() if len(x) > 1 else 0.0


def summary(res: Result, task: Task) -> dict:
    ett = res.to_threshold(task.threshold)
    fm, fs = mean_se(res.curve[-1])
    em, es = mean_se(res.final_expected)
    return {
        "method": res.label,
        "group": res.group,
        "setting": res.setting,
        "median": quantile(ett, 0.5),
        "q25": quantile(ett, 0.25),
        "q75": quantile(ett, 0.75),
        "success": float(torch.isfinite(ett).to(DTYPE).mean()),
        "final_mean_policy": fm,
        "final_mean_policy_se": fs,
        "final_expected": em,
        "final_expected_se": es,
        "ms_per_iteration": res.ms_per_iteration(),
        "episodes_to_threshold": [float(v) for v in ett],
        "episodes": [int(v) for v in res.episodes],
        "curve_mean": [float(v) for v in res.curve.mean(-1)],
    }


def _better(a: dict, b: dict) -> bool:
    """a beats b: lower median episodes-to-threshold, then higher success, then final return."""
    return (a["median"], -a["success"], -a["final_mean_policy"]) < (b["median"], -b["success"], -b["final_mean_policy"])


# ------------------------------------------------------------------------------- ours
def our_config(task: Task, algo: str, overrides: dict, seeds: int, base_seed: int, iterations: int | None = None) -> DictConfig:
    """The TrainConfig of one of our methods on the task, all seeds as trials."""
    c = OmegaConf.structured(TrainConfig)
    c.algo = OmegaConf.merge(c.algo, OmegaConf.load(CONFIGS / "algo" / f"{algo}.yaml"))
    c.env = task.env_cfg()
    c.seed = base_seed
    c.trials = seeds
    c.episodes = task.episodes
    c.iterations = task.iterations if iterations is None else iterations
    c.eval_episodes = 1  # the mean policy: one episode is exact (deterministic tasks)
    c.eval_every = 1
    c.checkpoint_every = c.iterations
    c.logger = OmegaConf.merge(c.logger, {"tensorboard": False, "csv": False, "progress": False, "plot": False})
    for key, value in overrides.items():
        OmegaConf.update(c, key, value, merge=False)
    return c


def initial_eta(task: Task, seeds: int, base_seed: int, dim: int, eta0_std: float = 1.0) -> torch.Tensor:
    """η₀ ``[S, d]`` exactly as ``pgpe_rl.train`` draws it for ``trials=S, seed=base_seed``."""
    return eta0_std * torch.randn(seeds, dim, generator=_gen(base_seed, "init", 0), dtype=DTYPE)


def final_expected(ev: Evaluator, eta: torch.Tensor, tau: torch.Tensor, base_seed: int) -> torch.Tensor:
    """Mean return of FINAL_SAMPLES θ ~ N(η, diag τ²) per seed: ``[S, d]`` → ``[S]``."""
    k = FINAL_SAMPLES[ev.task.name]
    g = torch.Generator().manual_seed(10_000 + base_seed)
    z = torch.randn(eta.shape[0], k, eta.shape[1], generator=g, dtype=DTYPE)
    return ev.returns(eta.unsqueeze(1) + tau.abs().unsqueeze(1) * z, seed=base_seed).mean(-1)


def run_ours(task: Task, ev: Evaluator, label: str, algo: str, overrides: dict, seeds: int, base_seed: int,
             iterations: int | None = None) -> Result:
    cfg = our_config(task, algo, overrides, seeds, base_seed, iterations)
    with tempfile.TemporaryDirectory() as run_dir:
        t0 = time.perf_counter()
        res = train(cfg, run_dir)
        wall = time.perf_counter() - t0
    eta, tau = res.params["eta"], res.params["tau"]
    setting = ", ".join(f"{k}={v}" for k, v in overrides.items()) or algo
    return Result(label, "ours", setting, res.eval_steps * task.episodes, res.mean_policy_return.to(DTYPE),
                  final_expected(ev, eta, tau, base_seed), wall, cfg.iterations, seeds)


# ------------------------------------------------------------------------------- peers
def _seed_of(base_seed: int, s: int) -> int:
    return 1_000_003 * base_seed + s


class _Lockstep:
    """S independent searchers, one per thread, whose fitness calls are gathered into one batched
    env call per round: each seed's algorithm runs on its own (own state, own generator), only
    the episodes of all seeds go through the env together, as ours do. Every seed makes the same
    number of calls per round (one population each), so a barrier gathers them."""

    def __init__(self, ev: Evaluator, seeds: int, base_seed: int):
        self.ev, self.base_seed = ev, base_seed
        self.inputs: list[torch.Tensor | None] = [None] * seeds
        self.outputs: torch.Tensor | None = None
        self.rounds = 0
        self.barrier = threading.Barrier(seeds, action=self._flush)

    def _flush(self) -> None:
        self.outputs = self.ev.returns(torch.stack(self.inputs), seed=self.base_seed + self.rounds)
        self.rounds += 1

    def __call__(self, s: int, theta: torch.Tensor) -> torch.Tensor:
        self.inputs[s] = theta
        self.barrier.wait()
        return self.outputs[s]

    def run(self, bodies: list) -> None:
        errors: list[BaseException] = []

        def guarded(body):
            try:
                body()
            except BaseException as err:  # noqa: BLE001 - re-raised below
                errors.append(err)
                self.barrier.abort()

        threads = [threading.Thread(target=guarded, args=(b,)) for b in bodies]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        real = [e for e in errors if not isinstance(e, threading.BrokenBarrierError)]
        if real or errors:
            raise (real or errors)[0]


#: the restart rule of IW-PGPE-OB+ (algo.restart.patience, fresh_eta, keep_best), given
#: to each peer's best grid point too: a check that our lead is not the restarts alone
PEER_RESTART_PATIENCE = 5


class _PeerRestarts:
    """IW-PGPE-OB+'s restart rule around a peer's searcher, for one seed: after ``patience``
    iterations whose sampled returns beat none of the search's own best, the search restarts from
    a fresh centre ~ N(0, I) (the peer's own constructor, τ₀ again); the best ended search (the
    mean return of the iteration it ended at) is kept and the run ends on it where it scored
    strictly higher than the last search. The library's own functions on a batch of one:
    ``pgpe_rl.estimators.stagnation_restart`` and ``keep_best_search``."""

    def __init__(self, patience: int, dim: int, seed: int):
        self.patience, self.dim = patience, dim
        self.gen = torch.Generator().manual_seed(seed)
        self.best = torch.full((1,), -math.inf, dtype=DTYPE)
        self.stale = torch.zeros(1, dtype=torch.int64)
        self.incumbent = (torch.full((1,), -math.inf, dtype=DTYPE), torch.zeros(1, dim, dtype=DTYPE),
                          torch.zeros(1, dim, dtype=DTYPE))
        self.last_score = -math.inf  # the last search's score; −∞ where it has just restarted

    def observe(self, returns: torch.Tensor, centre: torch.Tensor, stdev: torch.Tensor) -> torch.Tensor | None:
        """One iteration's sampled returns and the search's ρ after it; a fresh centre if it restarts."""
        from pgpe_rl.estimators import keep_best_search, stagnation_restart

        r = returns.to(DTYPE).reshape(1, -1)
        stdev = stdev.to(DTYPE).reshape(1, -1)
        _, self.best, self.stale, restarted = stagnation_restart(stdev, self.best, self.stale, r, self.patience, 1.0,
                                                                 reset_best=True)
        ended = (r.mean(-1), centre.to(DTYPE).reshape(1, -1).clone(), stdev.clone())
        self.incumbent = keep_best_search(self.incumbent, ended, restarted)
        self.last_score = -math.inf if bool(restarted) else float(ended[0])
        return torch.randn(self.dim, generator=self.gen, dtype=DTYPE) if bool(restarted) else None

    @property
    def inc_score(self) -> float:
        return float(self.incumbent[0])

    def final(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The (centre, stdev) to end on, or None to keep the last search's."""
        if self.inc_score > self.last_score:
            return self.incumbent[1][0], self.incumbent[2][0]
        return None


def run_evotorch(task: Task, ev: Evaluator, eta0: torch.Tensor, lr: float, base_seed: int, tau0: float = 1.0,
                 iterations: int | None = None, restart_patience: int | None = None) -> Result:
    """evotorch's PGPE class with its defaults, one searcher and one Problem per seed (with
    ``restart_patience``: IW-PGPE-OB+'s restart rule around it, :class:`_PeerRestarts`)."""
    import logging

    from evotorch import Problem
    from evotorch.algorithms import PGPE

    logging.getLogger("evotorch").setLevel(logging.WARNING)
    iters = task.iterations if iterations is None else iterations
    seeds, d = eta0.shape
    curve = torch.empty(iters + 1, seeds, dtype=DTYPE)
    final = torch.empty(2, seeds, d, dtype=DTYPE)
    lock = _Lockstep(ev, seeds, base_seed)

    restarters = [None if restart_patience is None else _PeerRestarts(restart_patience, d, 7_000_000 + _seed_of(base_seed, s))
                  for s in range(seeds)]

    def body(s: int) -> None:
        state: dict = {"searcher": None, "round": 0, "returns": None, "centre": eta0[s]}

        def fitness(x: torch.Tensor) -> torch.Tensor:
            # the population was drawn from the current centre: evaluate the centre (the mean
            # policy after the update that produced it) in the same batched call
            searcher = state["searcher"]
            centre = searcher.status["center"].to(DTYPE) if searcher is not None else state["centre"]
            r = lock(s, torch.cat([x.to(DTYPE), centre.unsqueeze(0)]))
            curve[state["round"], s] = r[-1]
            state["round"] += 1
            state["returns"] = r[:-1]
            return r[:-1].to(x.dtype)

        problem = Problem("max", fitness, solution_length=d, vectorized=True, dtype=DTYPE,
                          seed=_seed_of(base_seed, s), initial_bounds=(-1.0, 1.0))

        def searcher_from(centre: torch.Tensor):
            state["searcher"], state["centre"] = None, centre
            state["searcher"] = PGPE(problem, popsize=task.episodes, center_learning_rate=lr,
                                     stdev_learning_rate=EVOTORCH_STDEV_LR, stdev_init=tau0, center_init=centre.clone())

        searcher_from(eta0[s])
        for _ in range(iters + 1):  # step 1 only evaluates; steps 2.. update from it, then evaluate
            state["searcher"].step()
            st = state["searcher"].status
            if restarters[s] is not None:
                # a restarted search's first step only evaluates its fresh centre's population
                fresh = restarters[s].observe(state["returns"], st["center"].to(DTYPE), st["stdev"].to(DTYPE))
                if fresh is not None:
                    searcher_from(fresh)
        st = state["searcher"].status
        final[0, s], final[1, s] = st["center"].to(DTYPE), st["stdev"].to(DTYPE)

    t0 = time.perf_counter()
    lock.run([lambda s=s: body(s) for s in range(seeds)])
    wall = time.perf_counter() - t0
    return _peer_result(ev, "evotorch PGPE", f"lr={lr}", restarters, final, curve, wall, base_seed)


def _peer_result(ev: Evaluator, label: str, setting: str, restarters: list, final: torch.Tensor, curve: torch.Tensor,
                 wall: float, base_seed: int) -> Result:
    """A peer's Result from its curve ``[I+1, S]`` and final ``(centre, stdev)`` ``[2, S, d]``. With
    restarts, each seed first goes back to its best ended search where that scored strictly higher
    than the last search, and the mean policy it ends on is evaluated (the curve's last point, a test
    episode as every one)."""
    iters, seeds = curve.shape[0] - 1, curve.shape[1]
    if restarters[0] is not None:
        back = [s for s, r in enumerate(restarters) if r.final() is not None]
        for s in back:
            final[0, s], final[1, s] = restarters[s].final()
        if back:
            curve[-1, back] = ev.returns(final[0, back], seed=base_seed + iters)
        label, setting = label + " + restarts", setting + f", restarts P={restarters[0].patience}"
    fe = final_expected(ev, final[0], final[1], base_seed)
    return Result(label, "peer", setting, torch.arange(iters + 1) * ev.task.episodes, curve, fe, wall, iters, seeds)


def run_mushroom(task: Task, ev: Evaluator, eta0: torch.Tensor, eps: float, base_seed: int, tau0: float = 1.0,
                 iterations: int | None = None, restart_patience: int | None = None) -> Result:
    """MushroomRL's PGPE with AdaptiveOptimizer(eps), one agent per seed, stepped in lockstep
    (with ``restart_patience``: IW-PGPE-OB+'s restart rule around it, :class:`_PeerRestarts`)."""
    from mushroom_rl.algorithms.policy_search import PGPE
    from mushroom_rl.core import MDPInfo
    from mushroom_rl.distributions import GaussianDiagonalDistribution
    from mushroom_rl.utils.optimizers import AdaptiveOptimizer
    from mushroom_rl.utils.spaces import Box

    iters = task.iterations if iterations is None else iterations
    seeds, d = eta0.shape
    n = task.episodes
    curve = torch.empty(iters + 1, seeds, dtype=DTYPE)
    info = MDPInfo(Box(-np.inf, np.inf, (1,)), Box(-np.inf, np.inf, (1,)), float(ev.cfg.gamma), int(ev.cfg.horizon))
    t0 = time.perf_counter()
    def agent_from(centre: np.ndarray):
        # the policy argument is not used: we run the episodes (its distribution's θ through our env)
        dist = GaussianDiagonalDistribution(centre.copy(), tau0 * np.ones(d))
        return dist, PGPE(info, dist, None, AdaptiveOptimizer(eps=eps))

    dists, agents = map(list, zip(*[agent_from(eta0[s].numpy()) for s in range(seeds)]))
    restarters = [None if restart_patience is None else _PeerRestarts(restart_patience, d, 7_000_000 + _seed_of(base_seed, s))
                  for s in range(seeds)]
    # its distribution samples from NumPy's global generator: one saved state per seed
    rng = [np.random.RandomState(_seed_of(base_seed, s) % 2**32).get_state() for s in range(seeds)]
    saved = np.random.get_state()
    try:
        for it in range(iters + 1):
            means = torch.stack([torch.as_tensor(dist.get_parameters()[:d].copy(), dtype=DTYPE) for dist in dists])
            if it == iters:
                curve[it] = ev.returns(means, seed=base_seed + it)
                break
            thetas = []
            for s, dist in enumerate(dists):
                np.random.set_state(rng[s])
                thetas.append(np.stack([dist.sample() for _ in range(n)]))
                rng[s] = np.random.get_state()
            theta = torch.as_tensor(np.stack(thetas), dtype=DTYPE)  # [S, N, d]
            r = ev.returns(torch.cat([theta, means.unsqueeze(1)], 1), seed=base_seed + it)  # [S, N+1]
            curve[it] = r[:, -1]
            for s, agent in enumerate(agents):
                agent._update(r[s, :-1].numpy(), thetas[s])
                if restarters[s] is not None:
                    rho = torch.as_tensor(dists[s].get_parameters().copy(), dtype=DTYPE)
                    fresh = restarters[s].observe(r[s, :-1], rho[:d], rho[d:])
                    if fresh is not None:
                        dists[s], agents[s] = agent_from(fresh.numpy())
    finally:
        np.random.set_state(saved)
    wall = time.perf_counter() - t0
    params = torch.stack([torch.as_tensor(dist.get_parameters().copy(), dtype=DTYPE) for dist in dists])
    final = torch.stack([params[:, :d], params[:, d:]])
    return _peer_result(ev, "MushroomRL PGPE", f"eps={eps}", restarters, final, curve, wall, base_seed)


def calibrate_reach(model: str = "balanced") -> list[tuple[str, float, float]]:
    """The returns behind :data:`REACH_THRESHOLDS` on ``model``: hand-designed posture policies
    (the closest posture, raised against gravity's sag, and offset so the hand settles farther
    away) and θ ~ N(0, I). Returns (what, return, final hand–target distance [m])."""
    from pgpe_rl.envs import HumanoidReachEnv, IdentityFeatures
    from pgpe_rl.envs.humanoid import closest_configuration

    env = HumanoidReachEnv("reach-2dof", 1, dtype=DTYPE, model=model)
    posture, _ = closest_configuration(env.model, env.target)
    cases = [("closest posture", 0.0), ("raised 0.05 rad against the sag", 0.05)]
    cases += [(f"shoulder {d:+.2f} rad", d) for d in (-0.05, -0.10, 0.15, -0.2, 0.3, -0.4)]
    theta = torch.cat([env.posture_theta(posture + np.array([d, 0.0])).reshape(1, -1) for _, d in cases]).to(DTYPE)
    batch = collect_linear(HumanoidReachEnv("reach-2dof", len(cases), dtype=DTYPE, model=model), IdentityFeatures(4), theta,
                           horizon=100, gamma=0.9)
    dist = batch.trajectories["next", "distance"][..., -1, 0]
    out = [(what, float(batch.returns[i]), float(dist[i])) for i, (what, _) in enumerate(cases)]
    g = torch.Generator().manual_seed(0)
    r = Evaluator(TASKS["reach_2dof"].with_reach_model(model)).returns(torch.randn(2000, 8, generator=g, dtype=DTYPE))
    for q in (0.5, 0.99):
        out.append((f"θ ~ N(0, I), quantile {q}", float(torch.quantile(r, q)), math.nan))
    return out


# ------------------------------------------------------------------------------- report
def _fmt_eps(x: float, budget: int) -> str:
    return f"> {budget}" if math.isinf(x) else f"{x:.0f}"


def table(rows: list[dict], task: Task, seeds: int) -> str:
    """The markdown table of one task (best peer grid point per peer marked ★)."""
    best_of: dict[str, dict] = {}
    for r in rows:
        if r["group"] == "peer" and (r["method"] not in best_of or _better(r, best_of[r["method"]])):
            best_of[r["method"]] = r
    lines = [
        f"**{task.name}** — N = {task.episodes}, budget {task.budget} episodes, threshold {task.threshold:.4g}, "
        f"{seeds} seeds",
        "",
        "| method | setting | episodes to threshold: median | IQR | success | final mean-policy return | "
        "final expected return | ms / iteration |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        star = " ★" if best_of.get(r["method"]) is r else ""
        method, setting = (str(r[k]).replace("|", "\\|") for k in ("method", "setting"))  # pipes break a cell
        lines.append(
            f"| {method}{star} | {setting} | {_fmt_eps(r['median'], task.budget)} | "
            f"{_fmt_eps(r['q25'], task.budget)} – {_fmt_eps(r['q75'], task.budget)} | {100 * r['success']:.0f} % | "
            f"{r['final_mean_policy']:.2f} ± {r['final_mean_policy_se']:.2f} | "
            f"{r['final_expected']:.2f} ± {r['final_expected_se']:.2f} | {r['ms_per_iteration']:.1f} |"
        )
    return "\n".join(lines)


def ratio_line(rows: list[dict], task: Task, peer_tau0: float | None = None) -> tuple[str, dict]:
    """ours-best / peer-best of median episodes-to-threshold (peers restricted to one τ₀ if given)."""
    ours = next(r for r in rows if r["method"] == OURS_BEST)
    peers = [r for r in rows if r["group"] == "peer" and (peer_tau0 is None or r["tau0"] == peer_tau0)]
    best = peers[0]
    for r in peers[1:]:
        if _better(r, best):
            best = r
    # a peer whose median is censored (more than half its seeds never reach the threshold within
    # the budget) has a median > budget: the ratio is then only bounded, < ours / budget, and the
    # target counts as met only when that bound is ≤ 0.5
    censored = math.isinf(best["median"]) and not math.isinf(ours["median"])
    if math.isinf(ours["median"]):
        ratio = math.inf
    elif censored:
        ratio = ours["median"] / task.budget
    else:
        ratio = ours["median"] / best["median"]
    met = ratio <= 0.5 and ours["success"] >= best["success"]
    which = "all τ₀" if peer_tau0 is None else f"τ₀ = {peer_tau0:g}"
    text = (
        f"{task.name}: {OURS_BEST} / best peer ({best['method']}, {best['setting']}; peers at {which}) = "
        f"{_fmt_eps(ours['median'], task.budget)} / {_fmt_eps(best['median'], task.budget)} = {'< ' if censored else ''}{ratio:.2f} "
        f"(target ≤ 0.5); success {100 * ours['success']:.0f} % vs {100 * best['success']:.0f} % — "
        f"target {'met' if met else 'NOT met'}"
    )
    return text, {"ratio": ratio, "ratio_is_upper_bound": censored, "met": met, "peer": best["method"], "peer_setting": best["setting"],
                  "ours_median": ours["median"], "peer_median": best["median"],
                  "ours_success": ours["success"], "peer_success": best["success"]}


_COLORS = {"PGPE-OB": "C0", "IW-PGPE-OB": "C1", "Truncated IW-PGPE-OB": "C2", "IW-PGPE-OB+": "C3",
           "IW-PGPE-OB+ without restarts": "C7",
           "evotorch PGPE": "C4", "MushroomRL PGPE": "C5", "evotorch PGPE + restarts": "C8",
           "MushroomRL PGPE + restarts": "C9"}


def figure(tasks: dict[str, dict], path: str) -> None:
    """Mean-policy return (mean over seeds) and the fraction of seeds at the threshold, against
    episodes: ours, and the best grid point of each peer (at each τ₀). ``tasks``: name → the
    ``peers.json`` entry of the task (``rows``, ``seeds``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(tasks), figsize=(5.2 * len(tasks), 6.4), squeeze=False)
    for col, (name, entry) in enumerate(tasks.items()):
        task = TASKS[name]
        rows = entry["rows"]
        keep = [r for r in rows if r["group"] == "ours"]
        best: dict[tuple, dict] = {}
        for r in rows:
            key = (r["method"], r["tau0"])
            if r["group"] == "peer" and (key not in best or _better(r, best[key])):
                best[key] = r
        keep += list(best.values())
        for r in keep:
            x = torch.tensor(r["episodes"], dtype=DTYPE)
            # ours solid, peers dashed (from τ₀ = 1) or dotted (from a wider τ₀)
            style = dict(color=_COLORS.get(r["method"], "k"), lw=2.2 if r["method"] == OURS_BEST else 1.3,
                         ls="-" if r["group"] == "ours" else ("--" if r["tau0"] == 1.0 else ":"))
            label = r["method"] if r["group"] == "ours" else f"{r['method']} ({r['setting']})"
            axes[0, col].plot(x, r["curve_mean"], label=label, **style)
            ett = torch.tensor(r["episodes_to_threshold"], dtype=DTYPE)
            frac = (ett.unsqueeze(0) <= x.unsqueeze(1)).to(DTYPE).mean(-1)
            axes[1, col].step(x, frac, where="post", label=label, **style)
        axes[0, col].axhline(task.threshold, color="k", lw=0.6, ls=":")
        axes[0, col].set_title(f"{name}: mean policy θ = η, mean of {entry['seeds']} seeds", fontsize=9)
        axes[0, col].set_ylabel("return")
        axes[1, col].set_ylabel("fraction of seeds at the threshold")
        axes[1, col].set_xlabel("episodes")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
        axes[1, col].legend(fontsize=6.5, loc="upper left")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=72)
    plt.close(fig)


def run_task(task: Task, seeds: int, base_seed: int, peer_tau0s: list[float], iterations: int | None = None,
             log=print) -> tuple[list[Result], list[dict]]:
    ev = Evaluator(task)
    eta0 = initial_eta(task, seeds, base_seed, ev.dim)
    results: list[Result] = []
    rows: list[dict] = []

    def add(r: Result, tau0: float) -> None:
        s = summary(r, task)
        s["tau0"] = tau0
        results.append(r)
        rows.append(s)
        log(f"  {r.label:22s} {r.setting:40s} median {_fmt_eps(s['median'], task.budget):>6s} "
            f"success {100 * s['success']:3.0f} %  ({r.wall_s:.0f} s)")

    for tau0 in peer_tau0s:
        # with a wider initial search the grids scale with it: ClipUp's step by τ₀, the length
        # √eps of MushroomRL's step by τ₀ (eps by τ₀²)
        note = "" if tau0 == 1.0 else f", τ₀={tau0:g}"
        for lr in EVOTORCH_LRS[task.grid_key]:
            r = run_evotorch(task, ev, eta0, lr * tau0, base_seed, tau0=tau0, iterations=iterations)
            r.setting += note
            add(r, tau0)
        for eps in MUSHROOM_EPS[task.grid_key]:
            r = run_mushroom(task, ev, eta0, eps * tau0**2, base_seed, tau0=tau0, iterations=iterations)
            r.setting += note
            add(r, tau0)
    # each peer's best grid point (per τ₀) again with IW-PGPE-OB+'s restart rule
    for tau0 in peer_tau0s:
        for method, run, key in (("evotorch PGPE", run_evotorch, "lr"), ("MushroomRL PGPE", run_mushroom, "eps")):
            grid = [(res, row) for res, row in zip(results, rows) if res.label == method and row["tau0"] == tau0]
            best_res, best_row = grid[0]
            for res, row in grid[1:]:
                if _better(row, best_row):
                    best_res, best_row = res, row
            value = float(best_res.setting.split(",")[0].removeprefix(f"{key}="))
            r = run(task, ev, eta0, value, base_seed, tau0=tau0, iterations=iterations, restart_patience=PEER_RESTART_PATIENCE)
            r.setting += "" if tau0 == 1.0 else f", τ₀={tau0:g}"
            add(r, tau0)
    for label, (algo, overrides) in OURS.items():
        r = run_ours(task, ev, label, algo, overrides, seeds, base_seed, iterations)
        if label == OURS[OURS_BEST][0] or label == OURS_BEST:
            r.setting = f"configs/algo/{algo}.yaml"
        add(r, explore_start(our_config(task, algo, overrides, seeds, base_seed))[0])
        if not torch.equal(r.curve[0], results[0].curve[0]):
            raise AssertionError("ours and the peers did not start from the same mean policy")
    return results, rows


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", nargs="+", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--seeds", type=int, default=None, help=f"default: {SEEDS}")
    ap.add_argument("--budget", type=int, default=None,
                    help="episodes per seed, the same for every method (default: 1000 on both tasks)")
    ap.add_argument("--base-seed", type=int, default=0, help="reported seeds; ours were tuned on base seed 1")
    ap.add_argument("--peer-tau0", type=float, nargs="+", default=None,
                    help=f"initial τ of the peers on every task (default: {PEER_TAU0})")
    ap.add_argument("--out", default="outputs/peers")
    ap.add_argument("--figure", default=str(REPO / "docs" / "figures" / "peers.png"))
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (the machine is shared)")
    ap.add_argument("--quick", action="store_true", help="2 seeds, 3 iterations: a smoke run, no claims")
    ap.add_argument("--calibrate-reach", action="store_true", help="print the returns behind the reach threshold")
    ap.add_argument("--reach-model", choices=sorted(REACH_THRESHOLDS), default="balanced",
                    help="reach-2dof's env.reach_model (the default is pgpe-train's; 'original': the first reproduction's)")
    ap.add_argument("--replot", nargs="+", metavar="PEERS_JSON",
                    help="only draw --figure from the peers.json of earlier runs (tasks merged)")
    args = ap.parse_args(argv)
    if args.calibrate_reach:
        for what, ret, dist in calibrate_reach(args.reach_model):
            print(f"{what:40s} return {ret:7.3f}" + ("" if math.isnan(dist) else f"   hand {100 * dist:5.1f} cm from the target"))
        return {}
    if args.replot:
        merged: dict[str, dict] = {}
        for path in args.replot:
            with open(path) as f:
                merged.update(json.load(f)["tasks"])
        figure(merged, args.figure)
        return merged
    torch.set_num_threads(args.threads)
    iterations = 3 if args.quick else None
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    report: dict = {"base_seed": args.base_seed, "tasks": {}}
    md = []
    for name in args.task:
        task = TASKS[name].with_reach_model(args.reach_model)
        if args.budget is not None:
            task = dataclasses.replace(task, budget=args.budget)
        seeds = 2 if args.quick else (args.seeds or SEEDS[name])
        print(f"{name}: {seeds} seeds (base seed {args.base_seed}), N = {task.episodes}, budget {task.budget}")
        tau0s = list(args.peer_tau0 or PEER_TAU0[name])
        results, rows = run_task(task, seeds, args.base_seed, tau0s, iterations)
        ratios = [ratio_line(rows, task, 1.0)] if 1.0 in tau0s else []
        if len(tau0s) > 1 or 1.0 not in tau0s:
            ratios.append(ratio_line(rows, task))
        md.append(table(rows, task, seeds))
        md.extend(["", *[f"- {t}" for t, _ in ratios], ""])
        report["tasks"][name] = {"seeds": seeds, "peer_tau0": tau0s, "rows": rows, "ratios": [r for _, r in ratios]}
    text = "\n".join(md)
    print("\n" + text)
    with open(os.path.join(args.out, "peers.md"), "w") as f:
        f.write(text + "\n")
    with open(os.path.join(args.out, "peers.json"), "w") as f:
        json.dump(report, f, indent=1, default=float)
    # a quick run writes its figure next to its table, not over the committed one
    figure(report["tasks"], os.path.join(args.out, "peers.png") if args.quick else args.figure)
    print(f"\nwall time {time.perf_counter() - t0:.0f} s (shared machine); table: {args.out}/peers.md")
    return report


if __name__ == "__main__":
    main()
