"""The feature maps against the formulas of §3.4.2 and §4.3.2, written out here."""

from __future__ import annotations

import math

import pytest
import torch

from pgpe_rl.envs import CartPoleKernels, IdentityFeatures, MountainCarKernels


def test_cartpole_kernels_formula_and_order():
    states = torch.tensor(
        [[0.0, 0.0], [math.pi, 3 * math.pi], [5.0, -7.0], [2 * math.pi - 1e-3, 1.0]],
        dtype=torch.float64,
    )
    phi = CartPoleKernels()(states)
    assert phi.shape == (4, 20) and phi.dtype == torch.float64
    angles = [0, math.pi / 2, math.pi, 3 * math.pi / 2]
    vels = [-3 * math.pi, -3 * math.pi / 2, 0, 3 * math.pi / 2, 3 * math.pi]
    for s, row in zip(states.tolist(), phi):
        i = 0
        for c in angles:
            for cd in vels:
                d = ((math.cos(s[0]) - math.cos(c)) ** 2 + (math.sin(s[0]) - math.sin(c)) ** 2) / 4
                d += (s[1] - cd) ** 2 / (6 * math.pi) ** 2
                assert row[i].item() == pytest.approx(math.exp(-d / (2 * 0.5**2)), rel=1e-12)
                i += 1
    # at a centre its kernel is 1: (0, 0) is centre 2, (π, 3π) is centre 14
    assert phi[0, 2].item() == pytest.approx(1.0) and phi[1, 14].item() == pytest.approx(1.0)
    # the angle is polar: φ = 2π − 10⁻³ and φ = −10⁻³ are the same point
    same = CartPoleKernels()(torch.tensor([[-1e-3, 1.0]], dtype=torch.float64))
    torch.testing.assert_close(phi[3], same[0], rtol=1e-12, atol=1e-12)


def test_mountain_car_kernels_formula_and_order():
    states = torch.tensor([[-0.5, 0.3], [0.5, 1.5], [-1.2, -1.5]], dtype=torch.float32)
    phi = MountainCarKernels()(states)
    assert phi.shape == (3, 12) and phi.dtype == torch.float32
    centres = [(p, v) for p in (-1.2, -0.35, 0.5) for v in (-1.5, -0.5, 0.5, 1.5)]
    for s, row in zip(states.tolist(), phi):
        for i, (p, v) in enumerate(centres):
            expected = math.exp(-((s[0] - p) ** 2 + (s[1] - v) ** 2) / 2)
            assert row[i].item() == pytest.approx(expected, rel=1e-6)
    assert phi[1, 11].item() == pytest.approx(1.0) and phi[2, 0].item() == pytest.approx(1.0)
    # another width κ: exp(−‖s − c‖² / (2κ²)) (at κ = 1 a wrong power of κ would not show)
    wide = MountainCarKernels(kappa=0.5)(states.double())
    for s, row in zip(states.tolist(), wide):
        for i, (p, v) in enumerate(centres):
            assert row[i].item() == pytest.approx(math.exp(-((s[0] - p) ** 2 + (s[1] - v) ** 2) / (2 * 0.25)), rel=1e-12)


def test_feature_maps_broadcast_over_leading_dims():
    x = torch.randn(3, 5, 7, 2)
    assert CartPoleKernels()(x).shape == (3, 5, 7, 20)
    assert MountainCarKernels()(x).shape == (3, 5, 7, 12)
    assert IdentityFeatures(2)(x) is x
    with pytest.raises(ValueError, match="end in 3"):
        IdentityFeatures(3)(x)


def test_identity_bias_features_append_a_one():
    from pgpe_rl.envs import IdentityBiasFeatures

    phi = IdentityBiasFeatures(3)
    assert phi.out_features == 4
    s = torch.tensor([[1.0, -2.0, 3.5], [0.0, 0.0, 0.0]], dtype=torch.float64)
    out = phi(s)
    assert out.dtype == torch.float64 and out.tolist() == [[1.0, -2.0, 3.5, 1.0], [0.0, 0.0, 0.0, 1.0]]
    assert phi(torch.zeros(2, 5, 3, dtype=torch.float32)).shape == (2, 5, 4)
    # with θ = [W; b] (row-major [ℓ, k]), the linear policy's action is Wᵀs + b
    from pgpe_rl.policies import LinearPolicy

    w = torch.tensor([[0.5, -1.0], [2.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    b = torch.tensor([0.25, -3.0], dtype=torch.float64)
    policy = LinearPolicy(phi, torch.cat([w, b[None]]).reshape(1, -1).expand(2, -1), action_dim=2)
    torch.testing.assert_close(policy.act(s)["action"], s @ w + b, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="in_features must be >= 1"):
        IdentityBiasFeatures(0)
    with pytest.raises(ValueError, match="observation must end in 3"):
        phi(torch.zeros(2, 4))
