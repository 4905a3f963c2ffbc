"""Tests of the upper-body humanoid reaching env (thesis §4.3.3)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from pgpe_rl.envs.humanoid import (
    CONTROL_PERIOD,
    CONTROL_SUBSTEPS,
    COST_CAP,
    COST_WEIGHT,
    DISTANCE_SCALE,
    JOINT_NAMES,
    TASKS,
    HumanoidReachEnv,
    SimulationUnstableError,
    closest_configuration,
    hand_positions,
    load_model,
)

ARM = ("right_shoulder_pitch", "right_shoulder_roll", "right_elbow_pitch")


def _random_actions(env: HumanoidReachEnv, steps: int, seed: int = 0) -> torch.Tensor:
    """Uniform target angles over the joint ranges (and a bit beyond, to exercise clipping)."""
    g = torch.Generator().manual_seed(seed)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    u = torch.rand(steps, *low.shape, generator=g, dtype=low.dtype)
    return low + (high - low) * (1.2 * u - 0.1)


def _run(env: HumanoidReachEnv, actions: torch.Tensor) -> torch.Tensor:
    """Step ``env`` through ``actions`` ([T, N, k]); all outputs stacked ([T, N, ...])."""
    td = env.reset()
    out = []
    for a in actions:
        td["action"] = a.to(env.action_spec.dtype)
        td = env.step(td)
        out.append(td["next"].clone())
        td = td["next"]
    return torch.stack(out)


# -- the model ----------------------------------------------------------------------------------


def test_model_has_the_nine_hinge_joints_each_with_a_position_servo():
    m = load_model()
    assert m.njnt == 9 and m.nq == 9 and m.nu == 9
    assert sorted(m.joint(i).name for i in range(m.njnt)) == sorted(JOINT_NAMES)
    assert all(m.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE for i in range(m.njnt))
    for name in JOINT_NAMES:
        act, joint = m.actuator(name), m.joint(name)
        assert act.trnid[0] == joint.id
        kp = act.gainprm[0]
        assert kp > 0 and act.biasprm[1] == -kp and act.biasprm[2] < 0  # kp (u - q) - kv q̇
        np.testing.assert_allclose(act.ctrlrange, joint.range, rtol=1e-15)  # inheritrange="1"
        assert joint.range[0] <= 0.0 <= joint.range[1], "the initial pose must be in range"
    assert m.site("right_hand").id >= 0 and m.site("target").id >= 0


def test_initial_pose_stands_straight_with_the_arms_down():
    m = load_model()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    shoulder, hand = d.body("right_upper_arm").xpos, d.site("right_hand").xpos
    np.testing.assert_allclose(hand[:2], shoulder[:2], atol=1e-12)  # straight below
    assert shoulder[2] - hand[2] == pytest.approx(0.63)
    assert d.body("left_upper_arm").xpos[1] == pytest.approx(-shoulder[1])
    head = d.geom("head").xpos
    np.testing.assert_allclose(head[:2], d.body("torso").xpos[:2], atol=1e-12)  # upright


@pytest.mark.parametrize("task", sorted(TASKS))
def test_task_models_keep_only_their_joints_and_place_their_target(task):
    m = load_model(task)
    assert sorted(m.joint(i).name for i in range(m.njnt)) == sorted(TASKS[task].joints)
    assert sorted(m.actuator(i).name for i in range(m.nu)) == sorted(TASKS[task].joints)
    np.testing.assert_array_equal(m.site("target").pos, TASKS[task].target)
    # the held joints are welded at the initial pose: the body is where the full model has it
    full = load_model()
    d, dfull = mujoco.MjData(m), mujoco.MjData(full)
    mujoco.mj_forward(m, d), mujoco.mj_forward(full, dfull)
    np.testing.assert_allclose(d.site("right_hand").xpos, dfull.site("right_hand").xpos)


def test_hand_positions_match_mujoco_forward():
    m = load_model("reach-4dof")
    rng = np.random.default_rng(0)
    qpos = rng.uniform(m.jnt_range[:, 0], m.jnt_range[:, 1], size=(5, m.nq))
    d = mujoco.MjData(m)
    expected = []
    for q in qpos:
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        expected.append(d.site("right_hand").xpos.copy())
    np.testing.assert_allclose(hand_positions(m, qpos, chunk=2), np.array(expected), atol=1e-12)


# -- the targets --------------------------------------------------------------------------------


def test_reach_2dof_target_is_reachable_by_its_two_joints():
    m = load_model("reach-2dof")
    q, distance = closest_configuration(m, TASKS["reach-2dof"].target)
    assert distance < 0.05
    assert np.all(q >= m.jnt_range[:, 0]) and np.all(q <= m.jnt_range[:, 1])


def test_reach_4dof_target_is_out_of_reach_of_the_arm_alone():
    target = np.array(TASKS["reach-4dof"].target)
    m = load_model()
    # (1) a bound: the two shoulder axes meet at the shoulder centre, so the hand is never
    # farther from it than |shoulder→elbow| + |elbow→hand|, whatever the arm's angles
    for name in ARM:
        np.testing.assert_array_equal(m.joint(name).pos, 0.0)
    reach = np.linalg.norm(m.body("right_forearm").pos) + np.linalg.norm(m.site("right_hand").pos)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    shoulder = d.body("right_upper_arm").xpos
    assert np.linalg.norm(target - shoulder) - reach > 0.05

    # (2) a dense grid (≤ 2° apart) over the three arm joints' ranges, waist at 0, plus a margin:
    # any configuration is within h_j/2 of a grid point in each joint, and turning joint j by δ
    # moves the hand by at most r_j·δ, r_j the largest distance of the hand from joint j's
    # anchor (reach for the shoulder joints, |elbow→hand| for the elbow)
    m4 = load_model("reach-4dof")
    cols = [m4.joint(name).qposadr[0] for name in ARM]
    axes, spacing = [], []
    for name in ARM:
        lo, hi = m4.joint(name).range
        n = int(math.ceil((hi - lo) / math.radians(2.0))) + 1
        axes.append(np.linspace(lo, hi, n))
        spacing.append((hi - lo) / (n - 1))
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    qpos = np.zeros((len(grid), m4.nq))
    qpos[:, cols] = grid
    nearest = np.linalg.norm(hand_positions(m4, qpos) - target, axis=1).min()
    radius = np.array([reach, reach, np.linalg.norm(m.site("right_hand").pos)])
    margin = float(np.sum(radius * np.array(spacing) / 2))
    assert nearest - margin > 0.05, (nearest, margin)


def test_reach_4dof_target_is_reachable_with_the_waist():
    m = load_model("reach-4dof")
    q, distance = closest_configuration(m, TASKS["reach-4dof"].target)
    assert distance < 0.05
    assert q[m.joint("waist_yaw").qposadr[0]] > math.radians(20)  # turned left


def test_reach_9dof_has_the_4dof_target_and_reaches_it_with_the_4dof_posture():
    assert TASKS["reach-9dof"].target == TASKS["reach-4dof"].target
    m4, m9 = load_model("reach-4dof"), load_model("reach-9dof")
    q4, distance = closest_configuration(m4, TASKS["reach-4dof"].target, rounds=4)
    q9 = np.zeros(m9.nq)
    for i in range(m4.njnt):
        q9[m9.joint(m4.joint(i).name).qposadr[0]] = q4[m4.joint(i).qposadr[0]]
    hand = hand_positions(m9, q9[None])[0]
    assert np.linalg.norm(hand - TASKS["reach-9dof"].target) == pytest.approx(distance, abs=1e-9)
    assert distance < 0.05


# -- the env ------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", sorted(TASKS))
def test_check_env_specs(task):
    env = HumanoidReachEnv(task, 4)
    check_env_specs(env)
    k = len(TASKS[task].joints)
    assert env.observation_spec["observation"].shape == (4, 2 * k)
    assert env.action_spec.shape == (4, k)
    assert {2: 4, 4: 8, 9: 18}[k] == 2 * k


@pytest.mark.parametrize("model", ["balanced", "original"])
@pytest.mark.parametrize("task", sorted(TASKS))
def test_observation_lists_the_named_joints_angles_then_velocities(task, model):
    env = HumanoidReachEnv(task, 2, dtype=torch.float64, model=model)
    env.reset()
    joints = TASKS[task].joints
    k = len(joints)
    for j, name in enumerate(joints):
        env.sims.joint(name).qpos[:] = 0.1 + 0.01 * j
        env.sims.joint(name).qvel[:] = -1.0 - j
    obs = env.observation()
    for j, name in enumerate(joints):
        # "balanced": in fractions of the joint's range; "original": radians
        lo, hi = env.model.joint(name).range
        unit = 1.0 / (hi - lo) if model == "balanced" else 1.0
        assert torch.allclose(obs[:, j], torch.tensor((0.1 + 0.01 * j) * unit, dtype=torch.float64), rtol=1e-15, atol=0)
        # per control step
        assert torch.allclose(obs[:, k + j], torch.tensor((-1.0 - j) * CONTROL_PERIOD * unit, dtype=torch.float64),
                              rtol=1e-15, atol=0)
    # and a step's observation is the simulation's state after the step, by joint name
    td = env.reset()
    td["action"] = _random_actions(env, 1)[0]
    nxt = env.step(td)["next", "observation"]
    for j, name in enumerate(joints):
        lo, hi = env.model.joint(name).range
        unit = 1.0 / (hi - lo) if model == "balanced" else 1.0
        np.testing.assert_allclose(nxt[:, j].numpy(), env.sims.joint(name).qpos[:, 0] * unit, rtol=1e-15, atol=0)
        velocity = env.sims.joint(name).qvel[:, 0] * CONTROL_PERIOD * unit
        np.testing.assert_allclose(nxt[:, k + j].numpy(), velocity, rtol=1e-15, atol=0)


@pytest.mark.parametrize(("model", "k2"), [("balanced", 1.8e-6), ("original", 0.0005)])
def test_reward_matches_an_independent_simulation_of_the_formula(model, k2):
    """A plain MjData loop, torques from the servo law, hand and target from the model's sites."""
    env = HumanoidReachEnv("reach-4dof", 2, dtype=torch.float64, model=model)
    assert env.cost_weight == k2
    actions = _random_actions(env, 12, seed=1)
    out = _run(env, actions)
    m = load_model("reach-4dof")
    target = m.site("target").pos.copy()
    names = TASKS["reach-4dof"].joints
    joints = [m.joint(n) for n in names]
    acts = [m.actuator(n) for n in names]
    low = np.array([j.range[0] for j in joints])
    high = np.array([j.range[1] for j in joints])
    capped = 0
    for episode in range(2):
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        for t, a in enumerate(actions[:, episode].numpy()):
            u = np.clip(a + (low + high) / 2, low, high)
            for act, value in zip(acts, u):
                d.ctrl[act.id] = value
            cost = 0.0
            for _ in range(CONTROL_SUBSTEPS):
                q = np.array([d.qpos[j.qposadr[0]] for j in joints])
                qd = np.array([d.qvel[j.dofadr[0]] for j in joints])
                kp = np.array([act.gainprm[0] for act in acts])
                kv = -np.array([act.biasprm[2] for act in acts])
                fmax = np.array([act.forcerange[1] for act in acts])
                torque = np.clip(kp * (u - q) - kv * qd, -fmax, fmax)
                mujoco.mj_step(m, d)
                applied = d.actuator_force[[act.id for act in acts]]
                np.testing.assert_allclose(applied, torque, rtol=1e-9, atol=1e-9)
                cost += float(torque @ torque) / CONTROL_SUBSTEPS
            mujoco.mj_kinematics(m, d)
            distance = float(np.linalg.norm(d.site("right_hand").xpos - target))
            reward = math.exp(-DISTANCE_SCALE * distance) - k2 * min(cost, COST_CAP)
            capped += cost > COST_CAP
            got = out[t, episode]
            assert got["distance"].item() == pytest.approx(distance, rel=1e-9, abs=1e-12)
            assert got["control_cost"].item() == pytest.approx(cost, rel=1e-9)
            assert got["reward"].item() == pytest.approx(reward, rel=1e-9, abs=1e-12)
    assert capped > 0, "the cap of the control cost was not exercised"
    assert DISTANCE_SCALE == 10.0 and COST_WEIGHT == 0.0005 and COST_CAP == 10000.0  # thesis
    assert CONTROL_PERIOD == pytest.approx(CONTROL_SUBSTEPS * m.opt.timestep)


def test_actions_are_target_angles_from_the_range_centres_clipped_to_the_limits():
    env = HumanoidReachEnv("reach-2dof", 3, dtype=torch.float64)
    td = env.reset()
    centre = torch.as_tensor(env.action_origin)
    td["action"] = torch.stack([-centre, torch.zeros(2), torch.full((2,), 100.0)])
    env.step(td)
    np.testing.assert_array_equal(env.sims.bind("ctrl")[0], 0.0)  # the initial pose
    np.testing.assert_array_equal(env.sims.bind("ctrl")[1], env.action_origin)
    np.testing.assert_array_equal(env.sims.bind("ctrl")[2], env.joint_high)
    # targeting the initial pose holds it (the arms hang straight: no gravity torque)
    for _ in range(20):
        td = env.step(td)["next"].set("action", td["action"])
    assert np.abs(env.qpos()[0]).max() < 1e-12
    # Θ = 0 settles near the middle of the ranges (a few degrees of gravity sag)
    assert np.abs(env.qpos()[1] - env.action_origin).max() < math.radians(5)


def test_a_linear_policy_reaches_the_2dof_target_within_ten_steps():
    env = HumanoidReachEnv("reach-2dof", 1, dtype=torch.float64)
    posture, _ = closest_configuration(env.model, env.target)
    theta = env.posture_theta(posture)  # 2-DoF: the model's order is the task's
    td = env.rollout(30, lambda td: td.set("action", td["observation"] @ theta))
    distance = td["next", "distance"][0, :, 0]
    assert distance[0] > 0.3
    assert distance[:10].min() < 0.05
    assert distance[-1] < 0.05


def test_initial_policies_spread_above_the_cost_floor_in_9dof():
    """θ ~ N(0, I), the thesis' initial η with τ = 1, must give returns to learn from: not every
    step at the control-cost cap (the floor return is −0.0005·10000/(1 − 0.9) = −50). The
    original model (state in radians), whose velocity unit this test chose."""
    torch.manual_seed(0)
    env = HumanoidReachEnv("reach-9dof", 64, model="original")
    theta = torch.randn(64, 18, 9)

    def policy(td):
        return td.set("action", torch.einsum("nl,nlk->nk", td["observation"], theta))

    td = env.rollout(100, policy)
    reward = td["next", "reward"][..., 0].double()
    returns = (reward * 0.9 ** torch.arange(100, dtype=torch.float64)).sum(1)
    capped = (td["next", "control_cost"] > COST_CAP).double().mean()
    assert capped < 0.7
    assert (returns > -45).double().mean() > 0.3 and returns.std() > 3


def test_repeated_runs_are_bit_identical_at_any_thread_count():
    actions = _random_actions(HumanoidReachEnv("reach-9dof", 8), 15, seed=2)
    runs = []
    for threads in (1, 2, 1):
        env = HumanoidReachEnv("reach-9dof", 8, num_threads=threads)
        env.set_seed(0)
        runs.append(_run(env, actions))
    for other in runs[1:]:
        assert (other == runs[0]).all()
    env = HumanoidReachEnv("reach-9dof", 8, num_threads=2)
    env.set_seed(123)  # the default task has no randomness: the seed changes nothing
    assert (_run(env, actions) == runs[0]).all()


def test_seeded_initial_noise_is_bit_identical_and_differs_across_seeds():
    actions = _random_actions(HumanoidReachEnv("reach-4dof", 4), 5, seed=3)

    def run(seed):
        env = HumanoidReachEnv("reach-4dof", 4, init_noise=0.05)
        env.set_seed(seed)
        first = env.reset()["observation"]
        return first, _run(env, actions)

    (a0, a), (b0, b), (c0, c) = run(7), run(7), run(8)
    assert torch.equal(a0, b0) and (a == b).all()
    assert not torch.equal(a0, c0) and not torch.equal(a["observation"], c["observation"])
    assert a0[:, :4].abs().max() > 0  # the noise is there


def test_partial_reset_resets_only_the_masked_episodes():
    env = HumanoidReachEnv("reach-2dof", 3, dtype=torch.float64)
    td = _run(env, _random_actions(env, 4))[-1]
    before, steps_before = env.qpos(), env.steps
    env.reset(td.empty().set("_reset", torch.tensor([[True], [False], [True]])))
    after = env.qpos()
    np.testing.assert_array_equal(after[[0, 2]], 0.0)
    np.testing.assert_array_equal(after[1], before[1])
    assert list(env.steps) == [0, steps_before[1], 0]


# -- faults -------------------------------------------------------------------------------------


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    """MuJoCo appends its warnings to MUJOCO_LOG.TXT in the working directory: keep it out of
    the checkout."""
    monkeypatch.chdir(tmp_path)


def test_non_finite_action_is_a_clear_error_naming_the_episode_and_step(in_tmp):
    env = HumanoidReachEnv("reach-2dof", 3, dtype=torch.float64)
    td = env.reset()
    for _ in range(2):
        td["action"] = torch.zeros(3, 2)
        td = env.step(td)["next"]
    before = env.sims.state.copy()
    action = torch.zeros(3, 2)
    action[1, 0] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite action at episode 1, step 2"):
        env.step(td.set("action", action))
    np.testing.assert_array_equal(env.sims.state, before)  # nothing changed
    assert list(env.steps) == [2, 2, 2]


def test_absurd_gain_is_a_clear_error_naming_the_episode_and_step(in_tmp):
    env = HumanoidReachEnv("reach-2dof", 3, dtype=torch.float64)
    td = env.reset()
    td = env.step(td.set("action", torch.zeros(3, 2)))["next"]
    # episode 2's servos become absurdly stiff and unbounded: the integration blows up
    env.sims.expand("actuator_gainprm")[2, :, 0] = 1e12
    env.sims.expand("actuator_biasprm")[2, :, 1] = -1e12
    env.sims.expand("actuator_forcelimited")[2] = 0
    before = env.sims.state.copy()
    expected = r"episode 2 at step 1: MuJoCo warning mjWARN_BADQACC"
    with pytest.raises(SimulationUnstableError, match=expected) as err:
        env.step(td.set("action", torch.zeros(3, 2)))
    assert err.value.episode == 2 and err.value.step == 1
    np.testing.assert_array_equal(env.sims.state, before)  # restored
    assert not env.sims.warning.any()


def test_non_finite_state_is_a_clear_error_naming_the_episode(in_tmp):
    env = HumanoidReachEnv("reach-4dof", 3, dtype=torch.float64)
    td = env.reset()
    env.sims.joint("waist_yaw").qpos[1] = float("inf")
    with pytest.raises(SimulationUnstableError, match=r"episode 1 at step 0") as err:
        env.step(td.set("action", torch.zeros(3, 4)))
    assert err.value.episode == 1


def test_rollout_linear_is_the_episode_of_a_equals_theta_transpose_s_and_checks_its_shape():
    env = HumanoidReachEnv("reach-2dof", 3, dtype=torch.float64)
    theta = torch.randn(3, 4, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    td = env.rollout_linear(theta, 12)
    assert td.batch_size == torch.Size([3, 12])
    for n in range(3):  # each env's own gains, step by step, on an env of one
        one = HumanoidReachEnv("reach-2dof", 1, dtype=torch.float64)
        ref = one.rollout(12, lambda td: td.set("action", td["observation"] @ theta[n]))
        torch.testing.assert_close(td["action"][n], ref["action"][0], rtol=0, atol=1e-12)
        torch.testing.assert_close(td["next", "distance"][n], ref["next", "distance"][0], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match=r"theta: expected shape \[3, 4, 2\]"):
        env.rollout_linear(theta[:, :2], 12)


def test_closest_configuration_over_some_joints_holds_the_others():
    """free/held: only the named joints move, from the full range; the rest keep their angles."""
    m = load_model("reach-4dof")
    target = TASKS["reach-4dof"].target
    q_all, d_all = closest_configuration(m, target)
    waist = m.joint("waist_yaw").qposadr[0]
    arm = [m.joint(j).qposadr[0] for j in ("right_shoulder_pitch", "right_shoulder_roll", "right_elbow_pitch")]
    # the waist held where the full search put it: the arm alone finds that reach again
    q_arm, d_arm = closest_configuration(m, target, free=arm, held=q_all)
    assert q_arm[waist] == q_all[waist] and d_arm < d_all + 0.01
    # the waist held straight (0), with the arm started at a limit: the full range is still
    # searched, and the arm alone stays out of reach (the target is 9 cm beyond the straight arm)
    start = m.jnt_range[:, 1].copy()
    start[waist] = 0.0
    q_held, d_held = closest_configuration(m, target, free=arm, held=start)
    assert q_held[waist] == 0.0 and d_held > 0.05
    hand = hand_positions(m, q_held[None])[0]
    assert abs(np.linalg.norm(hand - np.asarray(target)) - d_held) < 1e-12
