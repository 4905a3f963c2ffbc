"""The reach tasks' reward model (§4.3.3's rule for k₂, ``pgpe_rl.envs.humanoid.balanced_cost_weight``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pgpe_rl.envs.humanoid import (
    COST_CAP,
    DISTANCE_SCALE,
    TASKS,
    THESIS_COST_WEIGHT,
    HumanoidReachEnv,
    balanced_cost_weight,
)

GAMMA, T = 0.9, 100


def _terms(task: str, model: str, draws: int = 256, seed: int = 7):
    """Mean discounted distance term and k₂-weighted cost term over Θ ~ N(0, I)."""
    env = HumanoidReachEnv(task, draws, dtype=torch.float64, model=model)
    k = len(env.task.joints)
    theta = torch.randn(draws, 2 * k, k, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    td = env.rollout(T, lambda td: td.set("action", torch.einsum("ni,nij->nj", td["observation"], theta)))
    disc = GAMMA ** torch.arange(T, dtype=torch.float64)
    dist = (torch.exp(-DISTANCE_SCALE * td["next", "distance"][..., 0]) * disc).sum(-1).mean()
    cost = (env.cost_weight * td["next", "control_cost"][..., 0].clamp(max=COST_CAP) * disc).sum(-1).mean()
    reward = (td["next", "reward"][..., 0] * disc).sum(-1).mean()
    return float(dist), float(cost), float(reward)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_shipped_k2_is_what_the_rule_measures(task):
    """The k₂ in TASKS is the rule's value (two significant figures): a change to the model that
    moves the terms apart fails here until k₂ is measured again."""
    assert TASKS[task].cost_weight == balanced_cost_weight(task)
    assert HumanoidReachEnv(task, 1).cost_weight == TASKS[task].cost_weight
    assert HumanoidReachEnv(task, 1, model="original").cost_weight == THESIS_COST_WEIGHT == 0.0005


@pytest.mark.parametrize("task", sorted(TASKS))
def test_balanced_terms_are_of_the_same_order_on_other_draws_and_the_original_are_not(task):
    """On draws the rule did not see (seed 7): the balanced model's terms within a factor 2 of
    each other; the original's cost term at least 10 times the distance term (why the learned
    policies of the first reproduction only saved torque)."""
    dist, cost, reward = _terms(task, "balanced")
    assert 0.5 < dist / cost < 2.0
    assert reward == pytest.approx(dist - cost, rel=1e-9, abs=1e-12)  # the env's reward is the formula
    dist0, cost0, _ = _terms(task, "original")
    assert cost0 > 10 * dist0
    assert dist0 > 0


def test_unrounded_rule_is_the_ratio_of_the_terms():
    k2 = balanced_cost_weight("reach-2dof", draws=64, seed=3, digits=None)
    env = HumanoidReachEnv("reach-2dof", 64, dtype=torch.float64, model="original")
    theta = torch.randn(64, 4, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    # the rule rolls out the balanced model's state units: same draws, same policy, so scale Θ
    # to act on the original's radians identically (Θ_bal s_bal = Θ_bal (S s_rad))
    scale = torch.as_tensor(HumanoidReachEnv("reach-2dof", 1).observation_scale)
    td = env.rollout(T, lambda td: td.set("action", torch.einsum("ni,nij->nj", td["observation"] * scale, theta)))
    disc = GAMMA ** torch.arange(T, dtype=torch.float64)
    dist = (torch.exp(-DISTANCE_SCALE * td["next", "distance"][..., 0]) * disc).sum(-1).mean()
    cost = (td["next", "control_cost"][..., 0].clamp(max=COST_CAP) * disc).sum(-1).mean()
    assert k2 == pytest.approx(float(dist / cost), rel=1e-9)
    assert balanced_cost_weight("reach-2dof", draws=64, seed=3, digits=1) == float(f"{k2:.1g}")


def test_the_balanced_reward_prefers_a_reach_to_parking_and_parking_to_chatter():
    """The order a reaching task needs: a hand-designed reaching Θ > Θ = 0 (the arm parks in the
    middle of its ranges, 15 cm away) > the mean over Θ ~ N(0, I), each by more than 3."""
    from pgpe_rl.envs.humanoid import closest_configuration

    env = HumanoidReachEnv("reach-2dof", 2, dtype=torch.float64)
    posture, _ = closest_configuration(env.model, env.target)
    # raised against the servos' gravity sag as scripts/make_filmstrip.py does
    command = posture.copy()
    for _ in range(3):
        th = env.posture_theta(command)
        td = env.rollout(T, lambda td: td.set("action", td["observation"] @ th))
        command = command + (posture - env.qpos_from_observation(td["next", "observation"][0, -1]))
    thetas = [env.posture_theta(command), torch.zeros(4, 2, dtype=torch.float64)]
    both = torch.stack(thetas)
    td = env.rollout(T, lambda td: td.set("action", torch.einsum("ni,nij->nj", td["observation"], both)))
    disc = GAMMA ** torch.arange(T, dtype=torch.float64)
    ret = (td["next", "reward"][..., 0] * disc).sum(-1)
    assert float(td["next", "distance"][0, -1, 0]) < 0.01
    _, _, random_mean = _terms("reach-2dof", "balanced")
    assert ret[0] > ret[1] + 3.0 > random_mean + 3.0
    assert np.isfinite(ret.numpy()).all()
