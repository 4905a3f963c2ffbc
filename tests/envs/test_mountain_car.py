"""Mountain car against §4.3.2 with the EXPERIMENTS.md resolution, and the force-bound claims."""

from __future__ import annotations

import math

import pytest
import torch

from pgpe_rl.envs import MountainCarEnv
from tests.envs._helpers import FnPolicy

T = 40


def reference_step(x: float, v: float, a: float, bound: float = 0.3) -> tuple[float, float]:
    """Velocity first, clipped to [−1.5, 1.5]; position clipped to [−1.2, 0.5]; wall stops."""
    f = min(max(a, -bound), bound)
    v = v + (-9.8 * 0.2 * math.cos(3 * x) + f / 0.2 - 0.3 * v) * 0.1
    v = min(max(v, -1.5), 1.5)
    x = x + v * 0.1
    if x <= -1.2:
        x = -1.2
        v = max(v, 0.0)
    x = min(x, 0.5)
    return x, v


def swing(obs: torch.Tensor, _step: int) -> torch.Tensor:
    """Bang-bang energy pumping: push with the velocity (left when at rest)."""
    push = torch.full_like(obs[:, 1:], 0.3)
    return torch.where(obs[:, 1:] > 0, push, -push)


def test_rollout_matches_the_equations():
    constants = torch.tensor([-5.0, -0.3, -0.1, 0.0, 0.2, 0.3, 5.0], dtype=torch.float64)
    n = constants.numel()

    def policy(obs, step):  # a mix of constant, clipped and state-dependent forces
        return torch.where(
            torch.arange(n).unsqueeze(-1) % 2 == 0, constants.unsqueeze(-1), swing(obs, step)
        )

    env = MountainCarEnv(n, dtype=torch.float64)
    data = env.rollout(T, FnPolicy(policy), break_when_any_done=False)
    for i in range(n):
        x, v = -math.pi / 6, 0.0
        for t in range(T):
            assert data["observation"][i, t].tolist() == pytest.approx([x, v], abs=1e-12)
            a = data["action"][i, t, 0].item()
            expected_a = constants[i].item() if i % 2 == 0 else (0.3 if v > 0 else -0.3)
            assert a == expected_a
            x, v = reference_step(x, v, a)
            assert data["next", "observation"][i, t].tolist() == pytest.approx([x, v], abs=1e-12)
            assert data["next", "reward"][i, t, 0].item() == (1.0 if x >= 0.45 else -1.0)


def test_starts_at_the_valley_bottom_at_rest():
    env = MountainCarEnv(4)
    obs = env.reset()["observation"]
    assert torch.allclose(obs[:, 0], torch.full((4,), -math.pi / 6))
    assert (obs[:, 1] == 0).all()
    # The bottom of sin(3x): derivative 3 cos(3x) vanishes, gravity term is zero there.
    assert abs(math.cos(3 * -math.pi / 6)) < 1e-12


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_constant_force_from_rest_never_reaches_the_goal(dtype):
    forces = torch.tensor([-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.25, 0.3, 10.0, -10.0], dtype=dtype)
    env = MountainCarEnv(forces.numel(), dtype=dtype)
    data = env.rollout(T, FnPolicy(lambda o, _: forces.unsqueeze(-1)), break_when_any_done=False)
    assert (data["next", "observation"][..., 0] < 0.45).all()
    assert (data["next", "reward"] == -1).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_a_swing_reaches_the_goal_within_T(dtype):
    env = MountainCarEnv(1, dtype=dtype)
    data = env.rollout(T, FnPolicy(swing), break_when_any_done=False)
    reached = data["next", "reward"][0, :, 0] == 1
    assert reached.any()


def test_a_stronger_bound_would_climb_directly():
    """The claim above depends on the bound: at 0.35 a constant push climbs (the test can fail)."""
    env = MountainCarEnv(1, force_bound=0.35, dtype=torch.float64)
    data = env.rollout(T, FnPolicy(lambda o, _: torch.full_like(o[:, :1], 0.35)),
                       break_when_any_done=False)
    assert (data["next", "reward"] == 1).any()


def test_left_wall_stops_the_car():
    env = MountainCarEnv(1, dtype=torch.float64)
    state = torch.tensor([[-1.19, -1.0]], dtype=torch.float64)
    (x, v), = env._transition(state, torch.tensor([[-0.3]], dtype=torch.float64))[0].tolist()
    assert x == -1.2 and v == 0.0
    state = torch.tensor([[0.49, 1.5]], dtype=torch.float64)
    (x, v), = env._transition(state, torch.tensor([[0.3]], dtype=torch.float64))[0].tolist()
    assert x == 0.5 and v > 0  # right edge: clipped, velocity kept (no termination at the goal)


def test_action_spec_is_the_force_bound():
    spec = MountainCarEnv(2, force_bound=0.25).action_spec
    assert spec.space.low.max().item() == pytest.approx(-0.25)
    assert spec.space.high.min().item() == pytest.approx(0.25)
