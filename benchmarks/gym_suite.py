"""Gymnasium suite (issue 13, item 3): episodes to a return threshold, ours against ARS V2-t and evotorch's PGPE.

    # peers in their own venv (never pgpe_rl's dependencies, never vendored):
    python3 -m venv .venv-peers                                 # in the repository root (git-ignored)
    .venv-peers/bin/pip install -c constraints.txt -r benchmarks/requirements-gym-suite.txt
    python benchmarks/gym_suite.py --quick                      # smoke: 1 seed, InvertedPendulum, seconds to a minute
    python benchmarks/gym_suite.py --seeds 100-109 --tune-seeds 0-2 --jobs 2 --out gym_suite_out   # the full run
    python benchmarks/gym_suite.py --report gym_suite_out       # table, JSON and figure again from the unit files

Tasks (:data:`TASKS`): InvertedPendulum-v5 (threshold 950), Hopper-v5 (3120) and HalfCheetah-v5
(3430) as in the ARS paper (Mania et al. 2018, there on MuJoCo v1), MountainCarContinuous-v0 (90).
``--threshold TASK=VALUE`` replaces a threshold where a budget makes it unreachable (say so where
results are reported); ``--budget TASK=EPISODES``, ``--population TASK=P`` likewise.

The same for every method on a task:

* the policy: linear, a = clip(Θᵀ[s̃; 1], low, high), Θ ∈ R^{(o+1)×k}, s̃ = (s − μ)/σ per
  coordinate with μ, σ the running mean and standard deviation of every state the method's
  training episodes visited (ARS V2's normaliser; σ = 1 where the variance is ≤ 1e-8), the map
  frozen within an iteration and refreshed after each update; actions clipped to the Box bounds;
* the population P (episodes per iteration), the episode budget, the horizon (the task's
  Gymnasium TimeLimit), and the evaluation: the mean policy (θ = η, ARS's M, evotorch's centre)
  every K iterations on ``--eval-episodes`` fresh test episodes, after that iteration's refresh.

Methods:

* ``iw_pgpe_ob`` (the thesis' IW-PGPE-OB) and ``iw_pgpe_ob_plus`` (IW-PGPE-OB+, the best
  configuration pgpe_rl ships, chosen on other tasks' tuning seeds: docs/winning.md), through
  pgpe_rl's own API: ``pgpe_rl.train.train`` with ``env=gym env.id=<id> env.normalize_obs=true
  env.features=identity_bias`` (docs/gym.md), trials=1 per seed, episodes=P; their episodes and
  evaluation episodes are run by pgpe_rl's collector (its own env seeds: the same task and reset
  distribution, other draws); they start from env=gym's start η₀ = 0, τ₀ = 0.5·h_j/√ℓ per
  coordinate (``env.tau0_action_fraction``, session 35; before it τ₀ = 0.3, chosen on the tuning
  seeds, and before that the thesis' η₀ ~ N(0, I), τ₀ = 1), the peers from Θ = 0 (each method's
  own perturbation); ``--set KEY=VALUE``
  adds an override to their runs (kept in the unit's spec); their evaluation also runs E episodes
  of θ ~ p(θ|ρ), not counted as training episodes;
* ``iw_pgpe_ob_plus_mis`` (only with ``--methods``): IW-PGPE-OB+ with multiple importance weights
  (``algo=iw_pgpe_ob_plus_mis``: each record weighed against the mixture of the window's
  samplers, the balance heuristic), a measured variant that the ratio never picks (:data:`MEASURED`),
  as any other pgpe_rl ``algo=`` name given to ``--methods`` (the REINFORCE family's comparators);
* ``ars`` — ARS V2-t written here from the paper's Algorithm 2 (:func:`ars_v2t`): N = P/2
  antithetic directions δ_k, the b best by max(r₊, r₋), M ← M + α/(b σ_R) Σ_top (r₊ − r₋) δ_k with
  σ_R the standard deviation of the 2b returns used (no step when σ_R = 0), M₀ = 0, the running
  normaliser above. α, ν, b per task in :data:`TASKS` (Hopper and HalfCheetah: the paper's V2-t
  values, N = 8, b = 4, α = 0.01, ν = 0.025 and N = 32, b = 4, α = 0.02, ν = 0.03; the other two
  tasks are not in the paper: values chosen here, not tuned). The paper's removal of Hopper's
  survival bonus during training is NOT applied: every method sees the same rewards.
* ``evotorch_lr<lr>`` — evotorch's ``PGPE`` with its defaults (ClipUp, centred ranking,
  symmetric sampling, stdev_max_change 0.2), stdev_learning_rate 0.1 and radius_init 0.27 (the
  values of evotorch's MuJoCo examples; it has no defaults for them), centre at 0, popsize P, the
  fitness our episodes of the policy above (``benchmarks/_gym_suite_evotorch.py``, a subprocess in
  the peers' venv, ``--peers-python``). Centre learning rates: :data:`EVOTORCH_LRS`; with
  ``--tune-seeds`` the grid runs on those seeds first and only the best rate per task (smallest
  median episodes-to-threshold, then highest final return) runs on the reported ``--seeds``.

Measured per (task, method, seed): the mean policy's curve, the episodes until it first reaches
the threshold (None: not within the budget), the final mean-policy return, env steps and wall
time (the table's steps/s is training env steps over the unit's whole wall time, start-up and
evaluations included: a planning number, not a speed comparison). Aggregated per (task, method): median and IQR of episodes-to-threshold (a seed that never
reaches it counts as > budget), success rate, final return mean ± se, and per task the ratio
(our best method's median) / (the best peer's median). Outputs in ``--out``: one JSON per unit
in ``units/`` (a rerun skips units already there with the same spec: the full run can be
resumed), ``gym_suite.json``, ``gym_suite.md`` and ``gym_suite.png`` (median return vs episodes).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and benchmarks/mujoco.py would
# shadow the mujoco package that Gymnasium's MuJoCo tasks import: drop the folder.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import numpy as np  # noqa: E402

REPO = _HERE.parent
DEFAULT_PEERS_PYTHON = os.environ.get("GYM_SUITE_PEERS_PYTHON", str(REPO / ".venv-peers" / "bin" / "python"))


@dataclass(frozen=True)
class Task:
    id: str
    threshold: float
    population: int  # P episodes per iteration, every method
    budget: int  # training episodes per (method, seed)
    horizon: int  # the Gymnasium TimeLimit
    ars_alpha: float
    ars_nu: float
    ars_top: int  # b ≤ P/2
    eval_every: int = 0  # K iterations; 0: about 40 evaluations over the budget


#: Budgets: the ARS paper's anchor (v1 tasks, 3 seeds) is Hopper 3120 in ~2000 and HalfCheetah
#: 3430 in ~1700 episodes; the budgets leave room beyond it.
TASKS = {
    "InvertedPendulum-v5": Task("InvertedPendulum-v5", 950.0, 10, 1000, 1000, 0.02, 0.03, 5),
    "Hopper-v5": Task("Hopper-v5", 3120.0, 16, 4000, 1000, 0.01, 0.025, 4),
    "HalfCheetah-v5": Task("HalfCheetah-v5", 3430.0, 64, 4000, 1000, 0.02, 0.03, 4),
    "MountainCarContinuous-v0": Task("MountainCarContinuous-v0", 90.0, 10, 2000, 999, 0.02, 0.03, 5),
}
OURS = ("iw_pgpe_ob", "iw_pgpe_ob_plus")
#: pgpe_rl variants measured beside the table's methods but never picked as "ours best" (they were
#: not chosen on other seeds): IW-PGPE-OB+ with multiple importance weights (algo.proposal=mixture).
#: Any other pgpe_rl method given to ``--methods`` (an ``algo=`` name: the REINFORCE family's
#: ``reinforce_ob``, ``iw_reinforce_ob``, ``tiw_enac``, ``rwr``, ``r3``, …) is measured the same way.
MEASURED = ("iw_pgpe_ob_plus_mis",)


def is_peer(method: str) -> bool:
    """A peer library's method (ARS V2-t, evotorch at a learning rate), not pgpe_rl's."""
    return method == "ars" or method.startswith("evotorch")
#: evotorch's centre learning rates (ClipUp's max speed is evotorch's default for each)
EVOTORCH_LRS = (0.005, 0.01125, 0.02, 0.05)


# ------------------------------------------------------------------ shared by every method (numpy)
class RunningNormalizer:
    """ARS V2's state normaliser: count, mean and sum of squared deviations of every state added
    (Chan et al.'s pairwise update, float64); the applied map (loc, scale) changes only at
    :meth:`refresh`. scale = √var (population variance, numpy's ddof=0), 1 where var ≤ min_var."""

    def __init__(self, dim: int, min_var: float = 1e-8):
        self.count = 0
        self.mean = np.zeros(dim)
        self.m2 = np.zeros(dim)
        self.loc = np.zeros(dim)
        self.scale = np.ones(dim)
        self.min_var = min_var

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64).reshape(-1, self.mean.shape[0])
        nb = x.shape[0]
        if nb == 0:
            return
        mb = x.mean(0)
        m2b = ((x - mb) ** 2).sum(0)
        tot = self.count + nb
        delta = mb - self.mean
        self.mean = self.mean + delta * (nb / tot)
        self.m2 = self.m2 + m2b + delta**2 * (self.count * nb / tot)
        self.count = tot

    @property
    def var(self) -> np.ndarray:
        return self.m2 / self.count if self.count > 0 else np.ones_like(self.m2)

    def refresh(self) -> None:
        var = self.var
        self.loc = self.mean.copy()
        self.scale = np.where(var > self.min_var, np.sqrt(np.maximum(var, self.min_var)), 1.0)

    def apply(self, s: np.ndarray) -> np.ndarray:
        return (s - self.loc) / self.scale


class Episodes:
    """n Gymnasium envs of one id stepped in this process; :meth:`run` plays one episode per Θ
    (each to its first terminated/truncated or the horizon) and returns (returns, lengths)."""

    def __init__(self, env_id: str, n: int, horizon: int):
        import gymnasium as gym

        self.envs = [gym.make(env_id) for _ in range(n)]
        space = self.envs[0].action_space
        self.low, self.high, self.act_dtype = space.low.astype(np.float64), space.high.astype(np.float64), space.dtype
        self.obs_dim = int(np.prod(self.envs[0].observation_space.shape))
        self.act_dim = int(np.prod(space.shape))
        self.horizon = horizon

    @property
    def param_shape(self) -> tuple[int, int]:
        return (self.obs_dim + 1, self.act_dim)

    def run(self, thetas: np.ndarray, norm: RunningNormalizer, seeds, update_normalizer: bool) -> tuple[np.ndarray, np.ndarray]:
        thetas = np.asarray(thetas, dtype=np.float64).reshape(-1, *self.param_shape)
        n = thetas.shape[0]
        if n > len(self.envs):
            raise ValueError(f"thetas={n} episodes for {len(self.envs)} envs")
        returns, lengths = np.zeros(n), np.zeros(n, dtype=np.int64)
        obs = np.stack([np.asarray(e.reset(seed=int(s))[0], dtype=np.float64).ravel() for e, s in zip(self.envs, seeds)])
        active, visited = np.arange(n), []
        for _ in range(self.horizon):
            if active.size == 0:
                break
            s = obs[active]
            visited.append(s.copy())
            x = np.concatenate([norm.apply(s), np.ones((active.size, 1))], 1)
            a = np.clip(np.einsum("no,nok->nk", x, thetas[active]), self.low, self.high)
            still = []
            for j, i in enumerate(active):
                o, r, term, trunc, _ = self.envs[i].step(a[j].astype(self.act_dtype))
                returns[i] += float(r)
                lengths[i] += 1
                obs[i] = np.asarray(o, dtype=np.float64).ravel()
                if not (term or trunc):
                    still.append(i)
            active = np.asarray(still, dtype=np.int64)
        if update_normalizer and visited:
            norm.update(np.concatenate(visited))
        return returns, lengths


def episode_seeds(seed: int, stream: int, iteration: int, n: int) -> list[int]:
    """Reset seeds of one collection: training (stream 0) and evaluation (stream 1) never share."""
    return [int(v) for v in np.random.SeedSequence([seed, stream, iteration]).generate_state(n)]


def eval_iterations(task: Task) -> tuple[int, int]:
    """(iterations, K) of a task's budget."""
    iters = max(1, task.budget // task.population)
    k = task.eval_every or max(1, round(iters / 40))
    return iters, k


def first_reach(curve_episodes, curve_returns, threshold: float):
    for e, r in zip(curve_episodes, curve_returns):
        if r >= threshold:
            return int(e)
    return None


def ars_step(M: np.ndarray, delta: np.ndarray, r_plus: np.ndarray, r_minus: np.ndarray, alpha: float, top: int) -> np.ndarray:
    """ARS V2-t's update (Mania et al. 2018, Algorithm 2, lines 6-7): the ``top`` = b directions
    with the largest max(r₊, r₋); M + α/(b σ_R) Σ_k (r₊,k − r₋,k) δ_k, σ_R the standard deviation
    of the 2b returns used. σ_R = 0 (all those returns equal, so every difference is 0): M."""
    order = np.argsort(-np.maximum(r_plus, r_minus), kind="stable")[:top]
    used = np.concatenate([r_plus[order], r_minus[order]])
    sigma_r = float(used.std())
    if not sigma_r > 0.0:
        return M.copy()
    g = np.tensordot(r_plus[order] - r_minus[order], delta[order], axes=1)
    return M + alpha / (top * sigma_r) * g


def ars_v2t(objective, M0: np.ndarray, iterations: int, n_dirs: int, top: int, alpha: float, nu: float,
            rng: np.random.Generator, after_step=None) -> np.ndarray:
    """ARS V2-t's loop: per iteration N antithetic perturbations M ± ν δ_k (δ ~ N(0, I)), their
    2N returns from ``objective(thetas [2N, *M.shape], iteration)`` (which also feeds the state
    normaliser), :func:`ars_step`, then ``after_step(M, iteration)`` (the normaliser's refresh, the
    evaluation)."""
    if not 1 <= top <= n_dirs:
        raise ValueError(f"ars top={top} must be in [1, n_dirs={n_dirs}]")
    M = np.array(M0, dtype=np.float64)
    for j in range(iterations):
        delta = rng.standard_normal((n_dirs, *M.shape))
        r = np.asarray(objective(np.concatenate([M + nu * delta, M - nu * delta]), j), dtype=np.float64)
        M = ars_step(M, delta, r[:n_dirs], r[n_dirs:], alpha, top)
        if after_step is not None:
            after_step(M, j)
    return M


def run_numpy_method(spec: dict, searcher) -> dict:
    """The loop the numpy-side methods share (ARS here, evotorch in its runner): ``searcher``
    gets (objective, after_step, iterations, shape) and runs; this keeps the episodes, the
    normaliser, the evaluation grid and the counts identical between them."""
    task = Task(**spec["task"])
    seed, n_eval = spec["seed"], spec["eval_episodes"]
    iters, k = eval_iterations(task)
    train_eps = Episodes(task.id, task.population, task.horizon)
    test_eps = Episodes(task.id, n_eval, task.horizon)
    norm = RunningNormalizer(train_eps.obs_dim)
    steps = [0]
    curve_e, curve_r = [], []

    def evaluate(M, it):
        r, _ = test_eps.run(np.broadcast_to(M, (n_eval, *M.shape)), norm, episode_seeds(seed, 1, it, n_eval), False)
        curve_e.append(it * task.population)
        curve_r.append(float(r.mean()))

    def objective(thetas, j):
        r, lengths = train_eps.run(thetas, norm, episode_seeds(seed, 0, j, len(thetas)), True)
        steps[0] += int(lengths.sum())
        return r

    def after_step(M, j):
        norm.refresh()
        if (j + 1) % k == 0 or j + 1 == iters:
            evaluate(M, j + 1)

    start = time.perf_counter()
    evaluate(np.zeros(train_eps.param_shape), 0)
    searcher(objective, after_step, iters, train_eps.param_shape)
    wall = time.perf_counter() - start
    return unit_result(spec, curve_e, curve_r, steps[0], wall)


def unit_result(spec: dict, curve_e, curve_r, steps: int, wall: float) -> dict:
    task = spec["task"]
    return {"spec": spec, "curve_episodes": [int(e) for e in curve_e], "curve_returns": [float(r) for r in curve_r],
            "episodes_to_threshold": first_reach(curve_e, curve_r, task["threshold"]), "final_return": float(curve_r[-1]),
            "env_steps": int(steps), "wall_s": float(wall)}


def run_ars(spec: dict) -> dict:
    task = Task(**spec["task"])
    rng = np.random.default_rng([spec["seed"], 7])

    def searcher(objective, after_step, iters, shape):
        ars_v2t(objective, np.zeros(shape), iters, task.population // 2, task.ars_top, task.ars_alpha, task.ars_nu, rng, after_step)

    return run_numpy_method(spec, searcher)


# ------------------------------------------------------------------------------- ours (pgpe_rl)
def run_ours(spec: dict) -> dict:
    import torch
    from hydra import compose, initialize_config_module

    from pgpe_rl.checkpoint import latest_checkpoint
    from pgpe_rl.config import register_configs
    from pgpe_rl.train import train

    torch.set_num_threads(1)
    task = Task(**spec["task"])
    iters, k = eval_iterations(task)
    overrides = ["env=gym", f"env.id={task.id}", f"env.horizon={task.horizon}", "env.normalize_obs=true",
                 "env.features=identity_bias", f"algo={spec['method']}", "trials=1", f"episodes={task.population}",
                 f"eval_episodes={spec['eval_episodes']}", f"eval_every={k}", f"iterations={iters}", f"seed={spec['seed']}",
                 "logger=none", f"checkpoint_every={iters}", "store.keep_trajectories=false", *spec.get("set", [])]
    register_configs()
    with initialize_config_module("pgpe_rl.configs", version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    with tempfile.TemporaryDirectory(prefix="gym_suite_") as run_dir:
        start = time.perf_counter()
        res = train(cfg, run_dir=run_dir)
        wall = time.perf_counter() - start
        history = latest_checkpoint(run_dir)["history"]
    lengths = [v for tag, _, v in history if tag == "train/episode_length"]
    steps = int(round(sum(lengths) * task.population))
    curve_e = [int(s) * task.population for s in res.eval_steps.tolist()]
    curve_r = res.mean_policy_return[:, 0].tolist()
    out = unit_result(spec, curve_e, curve_r, steps, wall)
    out["overrides"] = overrides
    return out


# ---------------------------------------------------------------------------------- the harness
def parse_seeds(text: str) -> list[int]:
    seeds: list[int] = []
    for part in text.split(","):
        if "-" in part.strip()[1:]:
            a, b = part.split("-", 1)
            seeds.extend(range(int(a), int(b) + 1))
        elif part.strip():
            seeds.append(int(part))
    if not seeds:
        raise SystemExit(f"--seeds={text!r}: no seed")
    return seeds


def parse_task_values(items, name: str, kind=float) -> dict[str, float]:
    out = {}
    for item in items or []:
        key, _, value = item.partition("=")
        if key not in TASKS or not value:
            raise SystemExit(f"--{name} {item!r}: expected TASK=VALUE with TASK one of {', '.join(TASKS)}")
        out[key] = kind(value)
    return out


def method_name(method: str, lr: float | None = None) -> str:
    return f"evotorch_lr{lr:g}" if method == "evotorch" else method


def unit_path(out: Path, spec: dict) -> Path:
    return out / "units" / f"{spec['task']['id']}__{method_name(spec['method'], spec.get('lr'))}__s{spec['seed']}.json"


def run_unit(spec: dict, out: Path, peers_python: str) -> dict:
    """One (task, method, seed) in its own process (one core each); reused if its file has the same spec."""
    path = unit_path(out, spec)
    if path.exists():
        old = json.loads(path.read_text())
        if old.get("spec") == spec:
            return old
    if spec["method"] == "evotorch":
        cmd = [peers_python, str(_HERE / "_gym_suite_evotorch.py"), "--unit", json.dumps(spec)]
    else:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--unit", json.dumps(spec)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "RL_LOGGING_LEVEL": "WARNING"}
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=str(REPO))
    if p.returncode != 0:
        raise RuntimeError(f"unit {path.name} failed ({p.returncode}):\n{p.stderr[-3000:]}")
    result = json.loads(p.stdout.strip().splitlines()[-1])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result))
    return result


def run_units(specs: list[dict], out: Path, peers_python: str, jobs: int) -> list[dict]:
    results = []
    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(run_unit, s, out, peers_python): s for s in specs}
        for f in concurrent.futures.as_completed(futures):
            r = f.result()
            s = r["spec"]
            print(f"  {s['task']['id']:<26} {method_name(s['method'], s.get('lr')):<18} seed {s['seed']:>4}: "
                  f"to threshold {r['episodes_to_threshold']}, final {r['final_return']:.1f}, "
                  f"{r['env_steps']} steps in {r['wall_s']:.1f} s ({r['env_steps'] / max(r['wall_s'], 1e-9):.0f} steps/s)", flush=True)
            results.append(r)
    return results


def summarise(results: list[dict], task: Task) -> dict:
    """Median/IQR of episodes-to-threshold (never reached = +inf, shown as > budget), success, final ± se."""
    e = np.array([math.inf if r["episodes_to_threshold"] is None else r["episodes_to_threshold"] for r in results], dtype=float)
    f = np.array([r["final_return"] for r in results])
    # a censored seed is > budget: a quantile that involves one is > budget too
    big = np.where(np.isfinite(e), e, task.budget + 1e12)
    q25, med, q75 = (float(v) if v <= task.budget else math.inf for v in np.percentile(big, [25, 50, 75]))
    return {"seeds": [r["spec"]["seed"] for r in results], "median": med, "q25": q25, "q75": q75,
            "success": float(np.isfinite(e).mean()), "final_mean": float(f.mean()),
            "final_se": float(f.std(ddof=1) / math.sqrt(len(f))) if len(f) > 1 else math.nan,
            "episodes": [None if not np.isfinite(v) else int(v) for v in e], "budget": task.budget,
            "steps_per_s": float(sum(r["env_steps"] for r in results) / max(sum(r["wall_s"] for r in results), 1e-9))}


def choose_lrs(tune: list[dict], tasks: dict[str, Task]) -> dict[str, float]:
    """evotorch's centre lr per task: the best summary (:func:`_better`) over the tuning units."""
    tuned = {}
    for tid, task in tasks.items():
        best = None
        for lr in sorted({r["spec"]["lr"] for r in tune if r["spec"]["task"]["id"] == tid and r["spec"]["method"] == "evotorch"}):
            sm = summarise([r for r in tune if r["spec"]["task"]["id"] == tid and r["spec"].get("lr") == lr], task)
            if _better(sm, best):
                best, tuned[tid] = sm, lr
    return tuned


def _better(a: dict, b: dict | None) -> bool:
    """Smaller median episodes, then higher success, then higher final return."""
    return b is None or (a["median"], -a["success"], -a["final_mean"]) < (b["median"], -b["success"], -b["final_mean"])


def _fmt_ep(v: float, budget: int) -> str:
    return f"> {budget}" if not math.isfinite(v) else f"{v:.0f}"


def report(summary: dict, out: Path, label: str) -> str:
    lines = [f"# Gymnasium suite{label}", "",
             "| task | threshold | P | budget | method | median episodes | IQR | success | final return ± se | steps/s |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for tid, t in summary["tasks"].items():
        for m, s in t["methods"].items():
            b = s["budget"]
            lines.append(f"| {tid} | {t['threshold']:g} | {t['population']} | {b} | {m} | {_fmt_ep(s['median'], b)} | "
                         f"{_fmt_ep(s['q25'], b)}–{_fmt_ep(s['q75'], b)} | {s['success']:.0%} | "
                         f"{s['final_mean']:.1f} ± {s['final_se']:.1f} | {s['steps_per_s']:.0f} |")
    lines += ["", "| task | ours best | peer best | ratio ours/peer (median episodes) | success ours / peer |", "| --- | --- | --- | --- | --- |"]
    for tid, t in summary["tasks"].items():
        r = t.get("ratio")
        lines.append(f"| {tid} | {t.get('ours_best')} | {t.get('peer_best')} | {r if isinstance(r, str) else (f'{r:.2f}' if r is not None else 'n/a')} | "
                     f"{t.get('success_ours', math.nan):.0%} / {t.get('success_peer', math.nan):.0%} |")
    if summary.get("tuned"):
        lines += ["", "evotorch centre learning rate chosen on the tuning seeds " + str(summary["tune_seeds"]) + ": "
                  + ", ".join(f"{k}: {v}" for k, v in summary["tuned"].items())]
    for note in summary.get("notes", []):
        lines += ["", note]
    text = "\n".join(lines) + "\n"
    (out / "gym_suite.md").write_text(text)
    return text


def figure(results: list[dict], summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(summary["tasks"])
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.8), squeeze=False)
    for ax, tid in zip(axes[0], tasks):
        for m in summary["tasks"][tid]["methods"]:
            rs = [r for r in results if r["spec"]["task"]["id"] == tid and method_name(r["spec"]["method"], r["spec"].get("lr")) == m
                  and r["spec"]["seed"] in summary["tasks"][tid]["methods"][m]["seeds"]]
            n = min(len(r["curve_returns"]) for r in rs)
            ax.plot(rs[0]["curve_episodes"][:n], np.median([r["curve_returns"][:n] for r in rs], 0), label=m)
        ax.axhline(summary["tasks"][tid]["threshold"], color="k", ls=":", lw=1)
        ax.set_title(tid)
        ax.set_xlabel("training episodes")
        ax.set_ylabel("median mean-policy return")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def aggregate(results: list[dict], tasks: dict[str, Task], seeds: list[int], tuned: dict, tune_seeds, notes, out: Path, label: str) -> dict:
    summary = {"tasks": {}, "tuned": tuned, "tune_seeds": tune_seeds, "notes": notes, "seeds": seeds}
    for tid, task in tasks.items():
        methods = {}
        for r in results:
            s = r["spec"]
            if s["task"]["id"] == tid and s["seed"] in seeds:
                methods.setdefault(method_name(s["method"], s.get("lr")), []).append(r)
        sums = {m: summarise(rs, task) for m, rs in sorted(methods.items())}
        t = {"threshold": task.threshold, "population": task.population, "budget": task.budget, "methods": sums}
        ours = peer = None
        for m, s in sums.items():
            if m in OURS and _better(s, sums.get(ours)):
                ours = m
            if is_peer(m) and _better(s, sums.get(peer)):
                peer = m
        if ours and peer:
            a, b = sums[ours]["median"], sums[peer]["median"]
            t["ratio"] = a / b if math.isfinite(a) and math.isfinite(b) else (f"≤ {a / task.budget:.2f} (peer > budget)" if math.isfinite(a) else "n/a (ours > budget)")
            t.update(ours_best=ours, peer_best=peer, success_ours=sums[ours]["success"], success_peer=sums[peer]["success"])
        summary["tasks"][tid] = t
    (out / "gym_suite.json").write_text(json.dumps({"summary": summary, "units": results}, indent=1, default=str))
    print(report(summary, out, label))
    figure(results, summary, out / "gym_suite.png")
    return summary


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.splitlines()[2:9]))
    p.add_argument("--tasks", default=",".join(TASKS), help="comma-separated Gymnasium ids of TASKS")
    p.add_argument("--seeds", default="100-109", help="reported seeds, e.g. 100-109 (disjoint from --tune-seeds)")
    p.add_argument("--tune-seeds", default=None, help="seeds for choosing evotorch's centre lr from EVOTORCH_LRS, e.g. 0-2; "
                                                      "without it every lr of the grid runs on the reported seeds")
    p.add_argument("--methods", default="iw_pgpe_ob,iw_pgpe_ob_plus,ars,evotorch")
    p.add_argument("--evotorch-lrs", default=",".join(f"{v:g}" for v in EVOTORCH_LRS))
    p.add_argument("--threshold", action="append", metavar="TASK=VALUE", help="replace a task's threshold (say so in the report)")
    p.add_argument("--budget", action="append", metavar="TASK=EPISODES")
    p.add_argument("--population", action="append", metavar="TASK=P", help="episodes per iteration, every method (even)")
    p.add_argument("--horizon", action="append", metavar="TASK=T")
    p.add_argument("--eval-every", type=int, default=0, help="K iterations between evaluations (0: ~40 over the budget)")
    p.add_argument("--eval-episodes", type=int, default=3)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a Hydra override for pgpe_rl's methods only (repeatable; kept in each unit's spec)")
    p.add_argument("--jobs", type=int, default=2, help="units run at once (one process, one core each)")
    p.add_argument("--peers-python", default=DEFAULT_PEERS_PYTHON, help="the python of the peers' venv (evotorch)")
    p.add_argument("--out", default="gym_suite_out")
    p.add_argument("--report", default=None, metavar="DIR", help="aggregate the unit files of DIR again, run nothing")
    p.add_argument("--quick", action="store_true", help="smoke: seed 100, InvertedPendulum, T=200, 60 episodes, threshold 100, "
                                                        "tuning on seed 0 over 2 lrs; no claims")
    p.add_argument("--unit", default=None, help=argparse.SUPPRESS)
    a = p.parse_args()

    if a.unit is not None:  # a child: one unit, its JSON on the last stdout line
        spec = json.loads(a.unit)
        print(json.dumps(run_ars(spec) if spec["method"] == "ars" else run_ours(spec)))
        return

    out = Path(a.report or a.out)
    out.mkdir(parents=True, exist_ok=True)
    label = ""
    if a.quick:
        a.tasks, a.seeds, a.tune_seeds = "InvertedPendulum-v5", "100", a.tune_seeds or "0"
        a.evotorch_lrs = ",".join(a.evotorch_lrs.split(",")[1:3])
        a.threshold = (a.threshold or []) + ["InvertedPendulum-v5=100"]
        a.budget = (a.budget or []) + ["InvertedPendulum-v5=60"]
        a.horizon = (a.horizon or []) + ["InvertedPendulum-v5=200"]
        a.eval_every, a.eval_episodes = a.eval_every or 2, 2
        label = " — SMOKE (--quick: 1 seed, T=200, 60 episodes, threshold 100; no claims)"
    tids = [t.strip() for t in a.tasks.split(",") if t.strip()]
    for t in tids:
        if t not in TASKS:
            raise SystemExit(f"--tasks: {t!r} is not one of {', '.join(TASKS)}")
    thr, bud = parse_task_values(a.threshold, "threshold"), parse_task_values(a.budget, "budget", int)
    pop, hor = parse_task_values(a.population, "population", int), parse_task_values(a.horizon, "horizon", int)
    tasks = {}
    notes = []
    for t in tids:
        task = replace(TASKS[t], threshold=thr.get(t, TASKS[t].threshold), budget=bud.get(t, TASKS[t].budget),
                       population=pop.get(t, TASKS[t].population), horizon=hor.get(t, TASKS[t].horizon), eval_every=a.eval_every)
        if task.population % 2 or task.population < 2:
            raise SystemExit(f"--population {t}={task.population}: must be even (antithetic / symmetric sampling)")
        task = replace(task, ars_top=min(task.ars_top, task.population // 2))
        if task.threshold != TASKS[t].threshold:
            notes.append(f"{t}: threshold {task.threshold:g} instead of {TASKS[t].threshold:g} (--threshold).")
        tasks[t] = task
    seeds = parse_seeds(a.seeds)
    tune_seeds = parse_seeds(a.tune_seeds) if a.tune_seeds else []
    if set(seeds) & set(tune_seeds):
        raise SystemExit(f"--seeds and --tune-seeds share {sorted(set(seeds) & set(tune_seeds))}: they must be disjoint")
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    lrs = [float(v) for v in a.evotorch_lrs.split(",") if v.strip()]

    if a.report:  # re-aggregate whatever unit files are there
        results = [json.loads(f.read_text()) for f in sorted((out / "units").glob("*.json"))]
        results = [r for r in results if r["spec"]["task"]["id"] in tasks]
        if not results:
            raise SystemExit(f"--report {a.report}: no unit files of --tasks {a.tasks} in {out / 'units'}")
        tasks = {t: Task(**next(r["spec"]["task"] for r in results if r["spec"]["task"]["id"] == t)) for t in tasks if any(r["spec"]["task"]["id"] == t for r in results)}
        # evotorch's lr as the run chose it on the tuning seeds; its other lrs' units on the
        # reported seeds (an earlier grid's choice) are left out, as the run leaves them
        tuned = choose_lrs([r for r in results if r["spec"]["seed"] in tune_seeds], tasks) if tune_seeds else {}
        results = [r for r in results if r["spec"]["method"] != "evotorch" or r["spec"]["task"]["id"] not in tuned
                   or r["spec"]["lr"] == tuned[r["spec"]["task"]["id"]]]
        aggregate(results, tasks, seeds, tuned, tune_seeds, notes, out, label)
        return

    if "evotorch" in methods and not Path(a.peers_python).exists():
        notes.append(f"evotorch skipped: no peers' python at {a.peers_python} (see benchmarks/requirements-gym-suite.txt).")
        methods.remove("evotorch")

    def spec(task, method, seed, lr=None):
        s = {"task": asdict(task), "method": method, "seed": seed, "eval_episodes": a.eval_episodes}
        if lr is not None:
            s["lr"] = lr
        if a.set and method not in ("ars", "evotorch"):
            s["set"] = list(a.set)
        return s

    start = time.perf_counter()
    tuned = {}
    results = []
    if "evotorch" in methods and tune_seeds and len(lrs) > 1:
        print(f"tuning evotorch's centre lr over {lrs} on seeds {tune_seeds}", flush=True)
        tune = run_units([spec(t, "evotorch", s, lr) for t in tasks.values() for lr in lrs for s in tune_seeds], out, a.peers_python, a.jobs)
        tuned = choose_lrs(tune, tasks)
        print(f"chosen: {tuned}", flush=True)
    specs = []
    for t in tasks.values():
        for m in methods:
            for s in seeds:
                if m == "evotorch":
                    specs += [spec(t, m, s, lr) for lr in ([tuned[t.id]] if t.id in tuned else lrs)]
                else:
                    specs.append(spec(t, m, s))
    print(f"{len(specs)} units on seeds {seeds} with {a.jobs} jobs", flush=True)
    results = run_units(specs, out, a.peers_python, a.jobs)
    notes.append(f"wall time of this invocation: {time.perf_counter() - start:.0f} s with --jobs {a.jobs}.")
    aggregate(results, tasks, seeds, tuned, tune_seeds, notes, out, label)


if __name__ == "__main__":
    main()
