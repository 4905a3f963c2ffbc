"""Records of the REINFORCE family over a few iterations, from behaviour policies near the
target (the newest iteration is on-policy), as the store returns them."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from pgpe_rl.distributions import LinearGaussianPolicyParams
from pgpe_rl.estimators import policy_log_prob

D64 = torch.float64


def gaussian_policy(gen, batch=(2,), ell=3, k=2) -> LinearGaussianPolicyParams:
    mu = torch.randn(*batch, ell, k, generator=gen, dtype=D64)
    return LinearGaussianPolicyParams(mu, 0.5 + torch.rand(*batch, k, generator=gen, dtype=D64))


def gaussian_records(gen, pol: LinearGaussianPolicyParams, n=6, t=5, iters=3) -> TensorDict:
    mu, sigma = pol.mu.detach(), pol.sigma.detach()
    batch = tuple(pol.batch_shape)
    ell, k = mu.shape[-2:]
    parts = []
    for it in range(iters):
        newest = it == iters - 1
        m = mu if newest else mu + 0.4 * torch.randn(mu.shape, generator=gen, dtype=D64)
        s = sigma if newest else sigma * 0.9
        f = torch.randn(*batch, n, t, ell, generator=gen, dtype=D64)
        a = f @ m.unsqueeze(-3) + s[..., None, None, :] * torch.randn(*batch, n, t, k, generator=gen, dtype=D64)
        parts.append(
            TensorDict(
                {
                    "features": f,
                    "action": a,
                    "return": -(a - 0.3).square().sum((-1, -2)),
                    "sample_log_prob": policy_log_prob(a, f, m, s).sum(-1),
                    "iteration": torch.full((*batch, n), it),
                },
                batch_size=[*batch, n],
            )
        )
    return torch.cat(parts, -1)
