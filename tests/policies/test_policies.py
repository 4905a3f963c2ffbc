"""The linear deterministic policy (Eq. 2.3) and the Gaussian policy (Eq. 4.3)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from pgpe_rl.envs import IdentityFeatures, MountainCarEnv, MountainCarKernels
from pgpe_rl.estimators.scores import policy_log_prob, policy_mean
from pgpe_rl.policies import GaussianPolicy, LinearPolicy


class Square(nn.Module):
    """φ(s) = (s, s²): ℓ = 2·obs_dim features, to test ℓ ≠ obs_dim."""

    def __init__(self, obs_dim: int) -> None:
        super().__init__()
        self.out_features = 2 * obs_dim

    def forward(self, obs):
        return torch.cat([obs, obs.square()], -1)


def test_linear_policy_is_theta_reshaped_row_major():
    n, ell, k = 5, 4, 3
    theta = torch.randn(n, ell * k, dtype=torch.float64)
    obs = torch.randn(n, 2, dtype=torch.float64)
    pol = LinearPolicy(Square(2), theta, action_dim=k, features_key="features")
    out = pol(TensorDict({"observation": obs}, [n]))
    phi = torch.cat([obs, obs.square()], -1)
    for i in range(n):
        expected = phi[i] @ theta[i].view(ell, k)  # DESIGN.md: features @ theta.view(ℓ, k)
        torch.testing.assert_close(out["action"][i], expected)
    assert torch.equal(out["features"], phi)
    assert pol.param_dim == ell * k and torch.equal(pol.theta, theta)


def test_scalar_case_is_bitwise_policy_mean():
    n = 1000
    theta, obs = torch.randn(n, 1), torch.randn(n, 1) * 10
    action = LinearPolicy(IdentityFeatures(1), theta).act(obs)["action"]
    via_policy_mean = policy_mean(obs.view(n, 1, 1, 1), theta.view(n, 1, 1)).view(n, 1)
    assert torch.equal(action, via_policy_mean)
    # policy_mean's ℓ = k = 1 shortcut is the 1×1 matmul, bit for bit
    assert torch.equal(action, torch.bmm(obs.view(n, 1, 1), theta.view(n, 1, 1)).view(n, 1))


def test_set_theta_replaces_theta_and_checks_shapes():
    pol = LinearPolicy(MountainCarKernels())
    with pytest.raises(RuntimeError, match="set_theta"):
        pol.act(torch.zeros(3, 2))
    with pytest.raises(ValueError, match=r"d = ℓ·k = 12·1 = 12"):
        pol.set_theta(torch.zeros(3, 11))
    pol.set_theta(torch.ones(3, 12))
    with pytest.raises(ValueError, match="N = 3"):
        pol.act(torch.zeros(4, 2))
    obs = torch.tensor([[-0.5, 0.0]] * 3)
    a1 = pol.act(obs)["action"]
    pol.set_theta(-2 * torch.ones(3, 12))
    assert torch.equal(pol.act(obs)["action"], -2 * a1)


def test_linear_policy_drives_an_env_rollout():
    env = MountainCarEnv(4, dtype=torch.float64)
    theta = torch.randn(4, 12, dtype=torch.float64)
    pol = LinearPolicy(MountainCarKernels(), theta)
    data = env.rollout(5, pol, break_when_any_done=False)
    phi = MountainCarKernels()(data["observation"])
    expected = (phi * theta.unsqueeze(1)).sum(-1, keepdim=True)
    torch.testing.assert_close(data["action"], expected)


def test_gaussian_policy_samples_and_log_prob():
    b, n, ell, k = 2, 3, 4, 2
    mu = torch.randn(b, ell, k, dtype=torch.float64)
    sigma = torch.rand(b, k, dtype=torch.float64) + 0.5
    obs = torch.randn(b * n, 2, dtype=torch.float64)
    pol = GaussianPolicy(Square(2), mu, sigma, generator=torch.Generator().manual_seed(3))
    out = pol.act(obs)
    # Re-derive the draw: randn([*B, N, 1, k]) from the same seed.
    noise = torch.randn((b, n, 1, k), generator=torch.Generator().manual_seed(3),
                        dtype=torch.float64)[:, :, 0]
    phi = torch.cat([obs, obs.square()], -1).view(b, n, ell)
    for i in range(b):
        for j in range(n):
            mean = phi[i, j] @ mu[i]  # trial i's parameters drive its N episodes
            a = mean + sigma[i] * noise[i, j]
            torch.testing.assert_close(out["action"][i * n + j], a)
            logp = sum(
                -0.5 * ((a[c] - mean[c]) / sigma[i, c]) ** 2
                - math.log(sigma[i, c]) - 0.5 * math.log(2 * math.pi)
                for c in range(k)
            )
            assert out["action_log_prob"][i * n + j].item() == pytest.approx(logp.item())
    # and the estimators' function agrees on the whole batch
    lp = policy_log_prob(out["action"].view(b, n, 1, k), phi.unsqueeze(-2), mu, sigma)
    torch.testing.assert_close(out["action_log_prob"], lp.view(-1))


def test_gaussian_policy_statistics():
    mu = torch.tensor([[[2.0]]])
    sigma = torch.tensor([[0.5]])
    pol = GaussianPolicy(IdentityFeatures(1), mu, sigma, generator=torch.Generator().manual_seed(0))
    a = pol.act(torch.ones(20000, 1))["action"]
    assert abs(a.mean().item() - 2.0) < 5 * 0.5 / math.sqrt(20000)
    assert a.std().item() == pytest.approx(0.5, rel=0.03)


def test_gaussian_policy_rejects_bad_parameters():
    with pytest.raises(ValueError, match="sigma must have shape"):
        GaussianPolicy(IdentityFeatures(1), torch.zeros(2, 1, 1), torch.ones(3, 1))
    with pytest.raises(ValueError, match="> 0"):
        GaussianPolicy(IdentityFeatures(1), torch.zeros(1, 1), torch.zeros(1))
    with pytest.raises(ValueError, match="ℓ = 12"):
        GaussianPolicy(MountainCarKernels(), torch.zeros(3, 1), torch.ones(1))
    pol = GaussianPolicy(IdentityFeatures(1), torch.zeros(3, 1, 1), torch.ones(3, 1))
    with pytest.raises(ValueError, match="3 trials"):
        pol.act(torch.zeros(4, 1))


def test_mlp_policy_is_its_layers_of_theta_computed_by_hand():
    """a = s·tanh(W₂ᵀ tanh(W₁ᵀ φ + b₁) + b₂) per episode, θ = [W₁ row-major, b₁, W₂, b₂]: each
    episode's action from its own θ row, against a hand loop (session 41's audit: no test read
    MLPPolicy's forward pass, and a network without biases or without the hidden tanh passed)."""
    from pgpe_rl.policies import MLPPolicy

    n, ell, hid, k, scale = 4, 4, 3, 2, 2.5
    pol = MLPPolicy(Square(2), [hid], action_dim=k, action_scale=scale)
    assert pol.param_dim == ell * hid + hid + hid * k + k
    gen = torch.Generator().manual_seed(3)
    theta = torch.randn(n, pol.param_dim, generator=gen, dtype=torch.float64)
    obs = torch.randn(n, 2, generator=gen, dtype=torch.float64)
    pol.set_theta(theta)
    out = pol(TensorDict({"observation": obs}, [n]))["action"]
    for e in range(n):
        t = theta[e]
        w1, b1 = t[: ell * hid].view(ell, hid), t[ell * hid : ell * hid + hid]
        rest = t[ell * hid + hid :]
        w2, b2 = rest[: hid * k].view(hid, k), rest[hid * k :]
        phi = torch.cat([obs[e], obs[e].square()])
        h = torch.tanh(phi @ w1 + b1)
        torch.testing.assert_close(out[e], scale * torch.tanh(h @ w2 + b2), rtol=1e-12, atol=0)
    with pytest.raises(RuntimeError, match="no theta"):
        MLPPolicy(Square(2), [hid]).act(obs)
