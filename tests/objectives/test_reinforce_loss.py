"""GaussianReinforceLoss: −∇ loss equals the REINFORCE estimators (Eq. 2.2, §3.3.1, §4.3.2)."""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict

from pgpe_rl.distributions import LinearGaussianPolicyParams
from pgpe_rl.estimators import (
    effective_sample_size,
    moving_average_baseline,
    policy_log_prob,
    reinforce_gradient,
    reinforce_optimal_baseline,
    self_normalize_log_weights,
    trajectory_log_weights,
    truncate_log_weights,
)
from pgpe_rl.objectives import GaussianReinforceLoss

D64 = torch.float64
B, N, T, ELL, K, ITERS = (2,), 4, 5, 3, 2, 2


def _policy(gen):
    return LinearGaussianPolicyParams(torch.randn(*B, ELL, K, generator=gen, dtype=D64), 0.5 + torch.rand(*B, K, generator=gen, dtype=D64))


def _records(gen, pol):
    mu, sigma = pol.mu.detach(), pol.sigma.detach()
    parts = []
    for it in range(ITERS):
        m = mu if it == ITERS - 1 else mu + 0.2 * torch.randn(mu.shape, generator=gen, dtype=D64)
        s = sigma if it == ITERS - 1 else sigma * 1.2
        f = torch.randn(*B, N, T, ELL, generator=gen, dtype=D64)
        a = f @ m.unsqueeze(-3) + s[:, None, None, :] * torch.randn(*B, N, T, K, generator=gen, dtype=D64)
        parts.append(
            TensorDict(
                {
                    "features": f,
                    "action": a,
                    "return": -a.square().sum((-1, -2)),
                    "sample_log_prob": policy_log_prob(a, f, m, s).sum(-1),
                    "iteration": torch.full((*B, N), it),
                },
                batch_size=[*B, N],
            )
        )
    return torch.cat(parts, -1)


COMBOS = [
    c
    for c in itertools.product(["none", "moving", "optimal"], ["none", "naive", "importance"], [None, 2.0], [False, True], [False, True])
    if not (c[0] == "moving" and c[1] != "none")
    and not ((c[2] is not None or c[3]) and c[1] != "importance")
    and not (c[4] and c[0] != "optimal")
]


@pytest.mark.parametrize("baseline,weighting,truncation,self_normalize,loo", COMBOS)
def test_minus_gradient_of_loss_is_the_estimator(gen, baseline, weighting, truncation, self_normalize, loo):
    pol = _policy(gen)
    td = _records(gen, pol)
    out = GaussianReinforceLoss(pol, baseline=baseline, weighting=weighting, truncation=truncation, self_normalize=self_normalize, leave_one_out=loo)(td)
    out["loss_reinforce"].backward()
    mu, sigma = pol.mu.detach(), pol.sigma.detach()
    sel = td[..., td["iteration"][0] == ITERS - 1] if weighting == "none" else td
    a, f, r = sel["action"], sel["features"], sel["return"]
    lw = None
    if weighting == "importance":
        lw, _ = truncate_log_weights(trajectory_log_weights(a, f, mu, sigma, sel["sample_log_prob"]), truncation)
        if self_normalize:
            lw = self_normalize_log_weights(lw)
    b = {"none": lambda: 0.0, "moving": lambda: moving_average_baseline(r, None, 0.1)[0],
         "optimal": lambda: reinforce_optimal_baseline(a, f, mu, sigma, r, lw, loo)}[baseline]()
    g = reinforce_gradient(a, f, mu, sigma, r, b, lw)
    torch.testing.assert_close(-pol.mu.grad, g.mu, rtol=0, atol=1e-10)
    torch.testing.assert_close(-pol.sigma.grad, g.sigma, rtol=0, atol=1e-10)
    torch.testing.assert_close(out["grad_norm"], g.norm(), rtol=0, atol=1e-10)
    if lw is not None:
        torch.testing.assert_close(out["ess"], effective_sample_size(lw), rtol=0, atol=1e-10)


def test_on_policy_importance_weights_are_exactly_one(gen):
    pol = _policy(gen)
    td = _records(gen, pol)
    td = td[..., td["iteration"][0] == ITERS - 1]
    out = GaussianReinforceLoss(pol, weighting="importance")(td)
    assert torch.equal(out["max_log_weight"], torch.zeros(B, dtype=D64))


def test_errors(gen):
    pol = _policy(gen)
    td = _records(gen, pol)
    with pytest.raises(ValueError, match="on-policy"):
        GaussianReinforceLoss(pol, baseline="moving", weighting="naive")
    bad = td.clone()
    bad["action"] = torch.zeros(*bad.batch_size, T, K + 1, dtype=D64)
    with pytest.raises(ValueError, match=r"'action' \(action\) must have shape \[2, 8, 5, 2\]"):
        GaussianReinforceLoss(pol, weighting="naive")(bad)
    td["return"][0, 1] = float("inf")
    with pytest.raises(ValueError, match=r"returns contains a non-finite value inf at index \(0, 1\)"):
        GaussianReinforceLoss(pol, weighting="naive")(td)
