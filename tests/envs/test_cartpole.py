"""Cart-pole swing-up against §3.4.2's equations, recomputed here one episode at a time."""

from __future__ import annotations

import math

import pytest
import torch
from torchrl.envs import TransformedEnv

from pgpe_rl.envs import CartPoleSwingUpEnv, wrap_angle
from tests.envs._helpers import FnPolicy

W, w, l, g, dt = 8.0, 2.0, 0.5, 9.8, 0.01
ALPHA = 1.0 / (W + w)  # the erratum: α = 1/(W + w)


def physics(phi: float, phi_dot: float, a: float) -> tuple[float, float]:
    """One decision step: 10 substeps of Δt = 0.01 s with the action held (thesis' update order)."""
    for _ in range(10):
        num = (
            g * math.sin(phi)
            - ALPHA * w * l * phi_dot**2 * math.sin(2 * phi) / 2
            + ALPHA * math.cos(phi) * a
        )
        phi_dot = phi_dot + num / (4 * l / 3 - ALPHA * w * l * math.cos(phi) ** 2) * dt
        phi = (phi + phi_dot * dt) % (2 * math.pi)
    return phi, phi_dot


def policy_fn(obs: torch.Tensor, _step: int) -> torch.Tensor:
    """A state-dependent test policy: a = 20 sin φ − 3 φ̇ + 5."""
    return (20 * torch.sin(obs[:, :1]) - 3 * obs[:, 1:] + 5).to(obs.dtype)


def test_rollout_matches_the_equations():
    n, horizon, seed = 6, 40, 11
    env = CartPoleSwingUpEnv(n, dtype=torch.float64, seed=seed)
    data = env.rollout(horizon, FnPolicy(policy_fn), break_when_any_done=False)
    # Initial state re-derived from the documented draw: u = rand(N, 2).
    u = torch.rand((n, 2), generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    for i in range(n):
        phi, phi_dot = 2 * math.pi * u[i, 0].item(), 3 * math.pi * (2 * u[i, 1].item() - 1)
        for t in range(horizon):
            obs = data["observation"][i, t]
            assert obs.tolist() == pytest.approx([phi, phi_dot], abs=1e-9)
            a = 20 * math.sin(phi) - 3 * phi_dot + 5
            assert data["action"][i, t, 0].item() == pytest.approx(a, abs=1e-9)
            phi, phi_dot = physics(phi, phi_dot, a)
            assert data["next", "observation"][i, t].tolist() == pytest.approx(
                [phi, phi_dot], abs=1e-9
            )
            assert data["next", "reward"][i, t, 0].item() == pytest.approx(math.cos(phi), abs=1e-9)


def test_no_frame_skip_wrapping():
    """10 substeps live inside _step: torchrl must not add a FrameSkipTransform."""
    env = CartPoleSwingUpEnv(3)
    assert type(env) is CartPoleSwingUpEnv and not isinstance(env, TransformedEnv)
    assert env.substeps == 10 and "frame_skip" not in env.__dict__


def test_angle_stays_in_range_and_initial_state_is_uniform():
    env = CartPoleSwingUpEnv(20000, seed=3)
    data = env.rollout(5, FnPolicy(lambda o, _: 50 * torch.ones_like(o[:, :1])),
                       break_when_any_done=False)
    phi = data["next", "observation"][..., 0]
    assert (phi >= 0).all() and (phi < 2 * math.pi).all()
    start = data["observation"][:, 0]
    assert (start[:, 0] >= 0).all() and (start[:, 0] < 2 * math.pi).all()
    assert (start[:, 1].abs() <= 3 * math.pi).all()
    # U[0, 2π) and U[−3π, 3π]: means π and 0, std 2π/√12 and 6π/√12 (5 standard errors).
    se = 1 / math.sqrt(20000)
    assert abs(start[:, 0].mean().item() - math.pi) < 5 * se * 2 * math.pi / math.sqrt(12)
    assert abs(start[:, 1].mean().item()) < 5 * se * 6 * math.pi / math.sqrt(12)
    assert start[:, 1].std().item() == pytest.approx(6 * math.pi / math.sqrt(12), rel=0.03)


def test_wrap_angle_float32_edge():
    x = torch.tensor([-1e-9, 2 * math.pi, 4 * math.pi + 0.5, -0.5], dtype=torch.float32)
    y = wrap_angle(x)
    assert (y >= 0).all() and (y < 2 * math.pi).all()


def test_action_bound_clips_the_force():
    env = CartPoleSwingUpEnv(1, dtype=torch.float64, action_bound=1.0, seed=0)
    state = torch.tensor([[1.0, 0.5]], dtype=torch.float64)
    clipped, _ = env._transition(state, torch.tensor([[100.0]], dtype=torch.float64))
    at_bound, _ = env._transition(state, torch.tensor([[1.0]], dtype=torch.float64))
    assert torch.equal(clipped, at_bound)
