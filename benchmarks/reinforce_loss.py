"""Time of one IW-REINFORCE-OB update (§4.3.2): the trajectory form against the statistics form.

The call a user makes, ``GaussianReinforceLoss(policy, baseline="optimal",
weighting="importance")(records)`` then ``backward()`` of its ``loss_reinforce`` into (M, σ), on
records shaped as the 9-DoF reach reuses them (all previous data: 10 trials × 1200 records,
T = 100, ℓ = 18, k = 9, float64), timed on the same records, interleaved in the same run:

* ``trajectories``: the records as they were before the statistics (``features``, ``action``,
  ``return``, ``sample_log_prob``): log-weights, b*, the scores and the surrogate's Σₜ log π
  each read the T steps, four passes of O(T·ℓ·k) per record;
* ``statistics``: the same records plus ``features_gram``, ``features_action``, ``action_sq``
  (what ``pgpe_rl.collectors.gaussian_batch`` now writes), one pass of O(ℓ²·k) per record.

Computing the statistics happens once per trajectory, at collection; its time for one
iteration's worth of trajectories (``--new`` records per trial) is printed for scale. Prints the
median wall and process-CPU time of ``--repeats`` interleaved rounds, the ratio trajectories /
statistics (median of the rounds' ratios), and the largest relative difference of the two
gradients. The machine this was written on is shared (2 cores): trust the ratio and the CPU
times more than the wall times.

    python benchmarks/reinforce_loss.py [--repeats 5] [--threads 1] [--trials 10 --records 1200]
"""

from __future__ import annotations

import argparse
import statistics as stats_lib
import sys
import time
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and benchmarks/mujoco.py would
# shadow the mujoco package (which torchrl, behind the loss module, imports): drop the folder.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from pgpe_rl.distributions import LinearGaussianPolicyParams  # noqa: E402
from pgpe_rl.estimators import policy_log_prob  # noqa: E402
from pgpe_rl.estimators.reinforce import trajectory_statistics  # noqa: E402
from pgpe_rl.objectives import GaussianReinforceLoss  # noqa: E402

D64 = torch.float64


def records(trials: int, n: int, t: int, ell: int, k: int, gen: torch.Generator) -> tuple[LinearGaussianPolicyParams, TensorDict]:
    """Records of behaviour policies near the target (σ near the floor 0.05, |a| ~ 1)."""
    mu = torch.randn(trials, ell, k, generator=gen, dtype=D64) / ell**0.5
    sigma = 0.05 + 0.1 * torch.rand(trials, k, generator=gen, dtype=D64)
    mu_b = mu.unsqueeze(1) + 0.01 * torch.randn(trials, n, ell, k, generator=gen, dtype=D64) / ell**0.5
    f = torch.randn(trials, n, t, ell, generator=gen, dtype=D64)
    a = f @ mu_b + sigma[:, None, None, :] * torch.randn(trials, n, t, k, generator=gen, dtype=D64)
    # each record under its own behaviour mean: records as the trial dims, one trajectory each
    log_q = policy_log_prob(a.unsqueeze(-3), f.unsqueeze(-3), mu_b, sigma.unsqueeze(-2).expand(trials, n, k)).sum(-1)[..., 0]
    td = TensorDict(
        {"features": f, "action": a, "return": -(a - 0.3).square().sum((-1, -2)), "sample_log_prob": log_q},
        batch_size=[trials, n],
    )
    return LinearGaussianPolicyParams(mu.clone(), sigma.clone()), td


def with_statistics(td: TensorDict) -> TensorDict:
    g, b, a = trajectory_statistics(td["action"], td["features"])
    out = td.clone(recurse=False)
    out.update({"features_gram": g, "features_action": b, "action_sq": a})
    return out


def timed(fn) -> tuple[float, float]:
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--records", type=int, default=1200)
    p.add_argument("--new", type=int, default=100, help="records per trial collected in one iteration")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--ell", type=int, default=18)
    p.add_argument("--k", type=int, default=9)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    pol, plain = records(args.trials, args.records, args.steps, args.ell, args.k, gen)
    full = with_statistics(plain)
    loss = GaussianReinforceLoss(pol, baseline="optimal", weighting="importance")

    def step(td):
        def run():
            pol.mu.grad = pol.sigma.grad = None
            loss(td)["loss_reinforce"].backward()
        return run

    grads = {}
    for name, td in (("trajectories", plain), ("statistics", full)):
        step(td)()  # warm-up
        grads[name] = (pol.mu.grad.clone(), pol.sigma.grad.clone())
    times = {"trajectories": [], "statistics": []}
    for _ in range(args.repeats):
        for name, td in (("trajectories", plain), ("statistics", full)):
            times[name].append(timed(step(td)))
    new = plain[:, : args.new]
    collect = [timed(lambda: trajectory_statistics(new["action"], new["features"])) for _ in range(args.repeats)]

    def med(xs, i):
        return stats_lib.median(x[i] for x in xs)

    print(f"records [{args.trials}, {args.records}] × T = {args.steps} × ℓ = {args.ell} × k = {args.k}, float64, "
          f"{args.threads} thread(s), median of {args.repeats} interleaved rounds")
    print(f"{'path':<14}{'wall s':>10}{'cpu s':>10}")
    for name, xs in times.items():
        print(f"{name:<14}{med(xs, 0):>10.4f}{med(xs, 1):>10.4f}")
    ratio_w = stats_lib.median(t[0] / s[0] for t, s in zip(times["trajectories"], times["statistics"]))
    ratio_c = stats_lib.median(t[1] / s[1] for t, s in zip(times["trajectories"], times["statistics"]))
    print(f"ratio trajectories / statistics: wall {ratio_w:.1f}x, cpu {ratio_c:.1f}x")
    print(f"statistics of one iteration's {args.new} new records per trial (once per trajectory, at collection): "
          f"wall {med(collect, 0):.4f} s, cpu {med(collect, 1):.4f} s")
    (gm_t, gs_t), (gm_s, gs_s) = grads["trajectories"], grads["statistics"]
    rel = max(float((gm_s - gm_t).abs().max() / gm_t.abs().max()), float((gs_s - gs_t).abs().max() / gs_t.abs().max()))
    print(f"largest relative difference of the gradients (max-norm per block): {rel:.2e}")


if __name__ == "__main__":
    main()
