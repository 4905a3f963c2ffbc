"""The toy system against §3.4.1's equations, recomputed here from re-derived noise draws."""

from __future__ import annotations

import math

import pytest
import torch

from pgpe_rl.envs import ToyEnv
from tests.envs._helpers import FnPolicy

THETA = [-0.5, -1.0, -1.5, 0.3, -0.1]


def reference(theta: list[float], horizon: int, seed: int, dtype: torch.dtype):
    """s' = s + a + ε, ε ~ N(0, 0.5²), s₁ ~ N(0, 1), a = θ s, r = exp(−s²/2 − a²/2) + 1.

    The draws follow ToyEnv's documented order: randn(N, 1) at reset, randn(N, 1) per step.
    The arithmetic is Python float64, one episode at a time.
    """
    g = torch.Generator().manual_seed(seed)
    n = len(theta)
    s = torch.randn((n, 1), generator=g, dtype=dtype)[:, 0].double().tolist()
    states, actions, rewards = [list(s)], [], []
    for _ in range(horizon):
        eps = torch.randn((n, 1), generator=g, dtype=dtype)[:, 0].double().tolist()
        a = [th * si for th, si in zip(theta, s)]
        rewards.append([math.exp(-si * si / 2 - ai * ai / 2) + 1 for si, ai in zip(s, a)])
        s = [si + ai + 0.5 * e for si, ai, e in zip(s, a, eps)]
        actions.append(a)
        states.append(list(s))
    t = lambda rows: torch.tensor(rows, dtype=torch.float64).T  # noqa: E731  [N, T]
    return t(states), t(actions), t(rewards)


def linear(theta: list[float]) -> FnPolicy:
    th = torch.tensor(theta, dtype=torch.float64)
    return FnPolicy(lambda obs, _: obs * th.to(obs.dtype).unsqueeze(-1))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_rollout_matches_the_equations(dtype):
    horizon, seed = 12, 123
    env = ToyEnv(len(THETA), dtype=dtype, seed=seed)
    data = env.rollout(horizon, linear(THETA), break_when_any_done=False)
    states, actions, rewards = reference(THETA, horizon, seed, dtype)
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-5)
    assert data["observation"].dtype == dtype
    torch.testing.assert_close(data["observation"][..., 0].double(), states[:, :-1], **tol)
    torch.testing.assert_close(data["next", "observation"][..., 0].double(), states[:, 1:], **tol)
    torch.testing.assert_close(data["action"][..., 0].double(), actions, **tol)
    torch.testing.assert_close(data["next", "reward"][..., 0].double(), rewards, **tol)
    assert not data["next", "done"].any() and not data["next", "terminated"].any()


def test_set_seed_reseeds_the_draws():
    env = ToyEnv(len(THETA), dtype=torch.float64, seed=0)
    env.set_seed(77)
    data = env.rollout(5, linear(THETA), break_when_any_done=False)
    states, _, _ = reference(THETA, 5, 77, torch.float64)
    torch.testing.assert_close(data["next", "observation"][..., 0], states[:, 1:])


def test_unstable_theta_keeps_returns_finite_and_unchanged():
    """θ = 5 over T = 50: |s| ~ 6^50 overflows float32; the clamp keeps every reward exact."""
    theta, horizon, seed = [5.0, 5.0, -7.0, 1.0], 50, 5
    env = ToyEnv(len(theta), seed=seed)  # float32, default state_bound = 100
    data = env.rollout(horizon, linear(theta), break_when_any_done=False)
    assert torch.isfinite(data["next", "observation"]).all()
    assert (data["next", "observation"].abs() == 100.0).any(), "the clamp was never exercised"
    # The unclamped system in float64 (6^50 ≈ 8e38 is finite there), same float32 noise draws.
    _, _, rewards = reference(theta, horizon, seed, torch.float32)
    assert torch.isfinite(rewards).all()
    torch.testing.assert_close(
        data["next", "reward"][..., 0].double(), rewards, rtol=1e-6, atol=1e-6
    )
    # Once diverged the reward is exactly 1, with or without the clamp.
    assert (data["next", "reward"][:, -10:] == 1.0).all()


def test_unclamped_unstable_theta_overflows_float32():
    """Without the clamp the printed equations overflow (the collector's error then fires)."""
    env = ToyEnv(2, state_bound=None, seed=5)
    data = env.rollout(50, linear([5.0, -7.0]), break_when_any_done=False)
    assert not torch.isfinite(data["next", "observation"]).all()


def test_invalid_arguments():
    with pytest.raises(ValueError, match="num_envs"):
        ToyEnv(0)
    with pytest.raises(ValueError, match="state_bound"):
        ToyEnv(3, state_bound=0.0)
    with pytest.raises(ValueError, match="dtype"):
        ToyEnv(3, dtype=torch.int64)
