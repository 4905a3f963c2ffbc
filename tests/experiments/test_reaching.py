"""The helpers of the humanoid reaching recipes (pgpe_rl.experiments.reaching, fig4_12)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pgpe_rl.experiments.fig4_12 import half_displacement_step
from pgpe_rl.experiments.reaching import mean_policy_theta, reach_step, typical_trial


def test_reach_step_is_one_based_and_needs_the_hand_to_stay():
    d = np.array([0.5, 0.04, 0.2, 0.03, 0.01, 0.02])
    assert reach_step(d, 0.05) == 4  # within 5 cm from the 4th step on
    assert reach_step(d, 0.05, stay=False) == 2  # first touch at step 2
    assert reach_step(np.array([0.01, 0.02]), 0.05) == 1
    assert reach_step(np.array([0.01, 0.2]), 0.05) is None  # leaves again
    assert reach_step(np.array([0.3, 0.2]), 0.05, stay=False) is None


def test_typical_trial_is_the_median():
    assert typical_trial(torch.tensor([3.0, -1.0, 7.0, 0.0, 5.0])) == 0  # median 3.0
    assert typical_trial(torch.tensor([4.0, 1.0, 2.0, 3.0])) == 2  # lower median 2.0


def test_half_displacement_step():
    q = np.array([0.0, 0.1, 0.4, 0.6, 1.0, 1.0])
    assert half_displacement_step(q, 0.05) == 3  # 0.6 ≥ 0.5 of the net 1.0
    assert half_displacement_step(-q, 0.05) == 3  # the sign of the motion does not matter
    assert half_displacement_step(np.array([0.0, 0.5, 0.0, 0.01]), 0.05) is None  # net 0.01: no move


@pytest.mark.parametrize("k", [1, 3])
def test_mean_policy_theta_of_reinforce_is_the_linear_policy_of_the_mean_action(k):
    """θ = M flattened row-major drives LinearPolicy to a = Mᵀφ(s), the Gaussian policy's mean."""
    from pgpe_rl.envs import IdentityFeatures
    from pgpe_rl.policies import LinearPolicy

    g = torch.Generator().manual_seed(0)
    mu = torch.randn(2, 4, k, generator=g, dtype=torch.float64)
    theta = mean_policy_theta({"mu": mu, "sigma": torch.ones(2, k, dtype=torch.float64)})
    obs = torch.randn(2, 4, generator=g, dtype=torch.float64)
    pol = LinearPolicy(IdentityFeatures(4), theta, action_dim=k)
    action = pol.act(obs)["action"]
    torch.testing.assert_close(action, torch.einsum("nl,nlk->nk", obs, mu))
    eta = torch.randn(2, 4 * k, generator=g, dtype=torch.float64)
    assert torch.equal(mean_policy_theta({"eta": eta, "tau": eta.abs()}), eta)
