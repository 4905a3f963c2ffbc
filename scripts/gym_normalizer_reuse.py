"""What a running observation normaliser does to importance-weighted reuse (docs/gym.md).

IW-PGPE-OB (``PGPELoss(baseline="optimal", weighting="importance")``, a window of the last 5
iterations) on Gymnasium's InvertedPendulum-v5 (T = 500, N = 10 episodes per iteration, linear
policy a = Θᵀ[s̃; 1] on the normalised state s̃, η₀ = 0, τ₀ = 1, steps of c = 0.2 in ρ-space), one
process, collected by :class:`pgpe_rl.collectors.EpisodeCollector`. Variants of the normaliser
(refreshed after each iteration's update, so each collection runs under one map):

* ``moving``: refreshed every iteration; the window keeps records earned under older maps;
* ``frozen``: refreshed for the first ``--freeze-after`` iterations, then fixed;
* ``clear``: refreshed every iteration, and the window emptied when a refresh moves the map by
  more than ``--clear-shift`` (max over coordinates of |Δμ|/σ + |log σ′/σ|);
* ``remap``: refreshed every iteration, and the window read through
  :func:`pgpe_rl.envs.remap_records`: each stale θ re-expressed as the θ′ that acts identically
  under the current map, with the exact density of θ′ (the reuse stays exact);
* ``remap-eta``: ``remap``, and η mapped the same way at each refresh (the mean policy does not
  jump; τ kept);
* ``raw``: no normaliser (reference); ``no-reuse``: ``moving`` with a window of 1 (reference).

Prints, per variant, mean ± SE over seeds of: the mean sampled return over all iterations (the
area under the learning curve) and over the last 5, the return of η at the end (10 evaluation episodes, the final map), and the mean
effective sample size of the window.

    python scripts/gym_normalizer_reuse.py [--seeds 3] [--iterations 25]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from pgpe_rl.collectors import EpisodeCollector, episode_policy
from pgpe_rl.data import EpisodeStore
from pgpe_rl.distributions import GaussianHyperPolicy
from pgpe_rl.envs import IdentityBiasFeatures, make_gym_env, remap_linear_theta, remap_records
from pgpe_rl.objectives import PGPELoss
from pgpe_rl.optim import NormalizedGradientAscent

VARIANTS = ("moving", "frozen", "clear", "remap", "remap-eta", "raw", "no-reuse")


def run(variant: str, seed: int, args: argparse.Namespace) -> dict[str, float]:
    n, horizon = args.episodes, args.horizon
    env = make_gym_env(args.env, n, seed=1000 * seed)
    eval_env = make_gym_env(args.env, 10, seed=10**6 + 1000 * seed)
    obs_dim = env.observation_spec["observation"].shape[-1]
    normalize = variant != "raw"
    policy = episode_policy(env, IdentityBiasFeatures(obs_dim), n, normalize_obs=normalize)
    evaluation = episode_policy(eval_env, IdentityBiasFeatures(obs_dim), 10, normalizer=policy.normalizer)
    d = policy.param_dim
    k = env.action_spec.shape[-1]
    hp = GaussianHyperPolicy(torch.zeros(1, d, dtype=torch.float64), tau=1.0)
    loss = PGPELoss(hp, baseline="optimal", weighting="importance")
    opt = NormalizedGradientAscent([hp.eta, hp.tau], lr=args.lr, trial_dims=1)
    window = 1 if variant == "no-reuse" else args.window
    store = EpisodeStore(window=window)
    gen = torch.Generator().manual_seed(seed)
    returns, ess, clears = [], [], 0
    with EpisodeCollector(env, policy, horizon=horizon) as collector, EpisodeCollector(eval_env, evaluation, horizon=horizon) as ev:
        for it in range(args.iterations):
            theta = hp.sample(n, generator=gen)
            batch = collector.collect(theta, gamma=1.0, iteration=it, eta=hp.eta.detach(), tau=hp.tau.detach())
            store.add(batch.records)
            returns.append(float(batch.returns.mean()))
            window_records = store.read()
            if variant.startswith("remap"):
                window_records = remap_records(window_records, policy.normalizer, action_dim=k)
            out = loss(window_records)
            ess.append(float(out["ess"].mean()))
            opt.zero_grad()
            out["loss_pgpe"].backward()
            opt.step()
            hp.clamp_tau_()
            if normalize and not (variant == "frozen" and it >= args.freeze_after):
                norm = policy.normalizer
                old = (norm.loc.clone(), norm.scale.clone())
                moved = float(norm.refresh().max())
                if variant == "remap-eta":
                    with torch.no_grad():
                        hp.eta.copy_(remap_linear_theta(hp.eta, *old, norm.loc, norm.scale, k)[0])
                if variant == "clear" and moved > args.clear_shift:
                    store, clears = EpisodeStore(window=window), clears + 1
        final = ev.collect(hp.eta.detach().expand(10, d).reshape(1, 10, d), gamma=1.0, update_normalizer=False)
    env.close()
    eval_env.close()
    return {"all": statistics.mean(returns), "last5": statistics.mean(returns[-5:]), "eta": float(final.returns.mean()), "ess": statistics.mean(ess), "clears": clears}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="InvertedPendulum-v5")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=25)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--horizon", type=int, default=500)
    parser.add_argument("--window", type=int, default=5)
    parser.add_argument("--lr", type=float, default=0.2)
    parser.add_argument("--freeze-after", type=int, default=5)
    parser.add_argument("--clear-shift", type=float, default=0.5)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"{args.env}, T = {args.horizon}, N = {args.episodes}, {args.iterations} iterations, window {args.window}, "
          f"c = {args.lr}, seeds 0..{args.seeds - 1}; mean ± SE over seeds")
    print(f"{'variant':<10}{'mean sampled return':>22}{'last-5 sampled':>18}{'return of η':>18}{'mean ESS':>10}{'clears':>8}{'s':>6}")
    results: dict[str, list[dict[str, float]]] = {}

    def stat(xs: list[float]) -> str:
        se = statistics.stdev(xs) / len(xs) ** 0.5 if len(xs) > 1 else 0.0
        return f"{statistics.mean(xs):.1f} ± {se:.1f}"

    for variant in args.variants:
        start = time.perf_counter()
        rows = results[variant] = [run(variant, seed, args) for seed in range(args.seeds)]
        print(f"{variant:<10}{stat([r['all'] for r in rows]):>22}{stat([r['last5'] for r in rows]):>18}"
              f"{stat([r['eta'] for r in rows]):>18}{statistics.mean(r['ess'] for r in rows):>10.1f}"
              f"{statistics.mean(r['clears'] for r in rows):>8.1f}{time.perf_counter() - start:>6.0f}", flush=True)
    base = args.variants[0]
    print(f"paired by seed (same env seeds and θ draws' generator), variant − {base}:")
    for variant in args.variants[1:]:
        diffs = {key: [r[key] - q[key] for r, q in zip(results[variant], results[base])] for key in ("all", "last5", "eta")}
        print(f"{variant:<10}{stat(diffs['all']):>22}{stat(diffs['last5']):>18}{stat(diffs['eta']):>18}")

if __name__ == "__main__":
    main()
