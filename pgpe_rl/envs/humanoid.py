"""Upper-body humanoid reaching in MuJoCo (thesis §4.3.3, Figs 4.8–4.15), as a batched TorchRL env.

The thesis' simulator of the CB-i humanoid is not public; ``assets/upper_body.xml`` is an MJCF
model built from its description (9 hinge joints, position-servo actuators, a right-hand site and
a target site), with the assumptions written in the file.

One :class:`HumanoidReachEnv` holds ``num_envs`` parallel episodes (batch ``[N]``), stepped
together by :class:`mujoco.batch.Batch` (closed loop, on a thread pool; bit-identical at any thread
count). Episodes have fixed length (the thesis' T = 100 is the caller's choice): the env never
terminates.

Choices the thesis leaves open, made here (see also the model file):

* **Control period** 50 ms = ``CONTROL_SUBSTEPS`` = 10 physics steps of 5 ms. The servos settle
  in about 0.2 s, so a reach takes the "about 10 steps" of Fig 4.11 and T = 100 steps is 5 s.
  The 5 ms timestep is accurate to millimetres for smooth motions (see the model file).
* **State** (thesis: "the current angle and the current angular velocity of each joint"): the
  active joints' angles (0 = the initial pose), then their angular velocities per control step
  (rad/s × 0.05 s), under ``"observation"``, ``[N, 2k]``, each **in fractions of its joint's
  range** (÷ (high − low) in rad; ``observation_scale``) in the default ``"balanced"`` model, in
  radians in the ``"original"`` one. The units are a choice the thesis leaves open and they
  decide what its start Θ ~ N(0, I) does. Rule: one unit for every joint, its range, so that a
  unit gain moves a target by a joint's whole range at most. Measured over 512 draws of Θ ~
  N(0, I) (T = 100; 2 / 4 / 9 DoF; ``scripts/reach_model_stats.py``), the share of commanded
  targets beyond the joint limits falls
  from 0.41 / 0.60 / 0.75 (radians) to 0.07 / 0.18 / 0.41, of joints ending at a limit from
  0.35 / 0.52 / 0.57 to 0.07 / 0.19 / 0.39, of steps at the cost cap from 0 / 0.15 / 0.42 to
  0 / 0.02 / 0.24. (Velocities in rad/s rather than per step were worse still: 87 % (4-DoF)
  and 100 % (9-DoF) of the steps at the cap.)
* **Action** (thesis: "the target angle of each joint"): the active joints' target angles
  *measured from the centre of each joint's range*, ``[N, k]``, under ``"action"``, bounded by the
  joint limits (± half the range); the env clips out-of-range targets to the limits (the policy
  Θᵀs is unbounded). Departure: the thesis does not say where angles are measured from. The
  state starts at s₀ = 0 (the initial pose, at rest), so with targets measured from the initial
  pose the linear policy a = Θᵀφ(s), φ(s) = s, would command the initial pose at every step, for
  every Θ: no episode would ever move. With centred targets the closed loop is
  q ← centre + Θᵀ s(q, q̇), s in the state's units. Θ = 0 moves to the middle of the ranges; a
  posture q* is a fixed point when Θᵀs(q*, 0) = q* − centre, stable (roughly; the servos lag)
  when the eigenvalues of the loop's angle gain lie in about (−1.8, 1). Reaching postures lie beyond the middle of the ranges as
  seen from the arms-down pose, where such fixed points need gains of order 1 (measuring the
  *state* from the centre instead would need gains above 1 there, i.e. unstable fixed points).
  The price: the first action, Θᵀs₀ = 0, is the same for every Θ (as it is for any linear policy
  of a state that starts at 0), so every episode begins by commanding the middle of the ranges.
* **Control cost** cₜ = Σⱼ mean over the 10 substeps of τⱼ², the squared actuator torque [N m]²
  summed over the active joints (the thesis: "the sum of control costs for each joint"; torques,
  not angles, so that holding the arm out against gravity costs, and the shoulder, which carries
  the arm, costs more than the elbow, as in Fig 4.10). Holding the arm out costs about 100; a
  joint at its torque limit 2500–6400. The first step (the move towards the middle of the ranges,
  identical for every Θ) costs about 7700 with 2 DoF and beyond the cap with 4 and 9.
* **Reward** rₜ = exp(−10 dₜ) − k₂ min{cₜ, 10000}, dₜ the distance [m] between the right-hand
  site and the target after the step's physics, cₜ the cost of the step's torques. **k₂ by
  §4.3.3's rule** ("to keep the value of exp(−10 dₜ) and cₜ in the reward function to the same
  order of magnitude, we need to choose k₁ and k₂ reasonably"): k₁ = 1 and k₂ the ratio of the
  two terms' discounted sums, mean over Θ ~ N(0, I) (:func:`balanced_cost_weight`, 512 draws,
  two significant figures): 1.6·10⁻⁴ (2 DoF), 1.8·10⁻⁶ (4), 1.2·10⁻⁶ (9), shipped in ``TASKS``.
  With the thesis' k₂ = 0.0005 in our unit (the ``"original"`` model) the cost term was 14
  (2 DoF) to 610 (9 DoF) times the distance term, and the learned policies only saved torque:
  they parked the arm where gravity needs none (``docs/reaching.md``). Under the balanced model
  a hand-designed reach returns 5.8 on 2-DoF, Θ = 0 (parked 15 cm away) 0.59, the mean of
  Θ ~ N(0, I) about 0; under the original, 2.0, −3.2 and −10.
* **Inactive joints** ("the other joints held"): removed from the task's model, which welds their
  bodies at the initial pose (0); they are neither observed nor actuated, and cost nothing.
* **Targets** (``TASKS``): 2-DoF in front of the right shoulder at chest height, within reach of
  the two joints; 4- and 9-DoF ahead of the body's centre, 0.73 m from the right shoulder, beyond
  the arm's 0.63 m but within reach once the waist turns left by about 35° or more.
* **Randomness**: none by default (fixed initial pose and target, deterministic physics); repeated
  runs are identical. ``init_noise`` > 0 adds Gaussian noise to the initial angles, drawn from the
  generator that ``set_seed`` seeds.

An unstable simulation (a MuJoCo warning, a MuJoCo error, a non-finite state) raises
:class:`SimulationUnstableError` naming the episode (batch index) and the step; a non-finite
action raises ``ValueError`` likewise. Both are raised with the simulations restored to their state
before the step.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

# The OpenGL backend for offscreen rendering is chosen in pgpe_rl/__init__.py, before torchrl
# (which imports mujoco eagerly) can load mujoco with its default.
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from mujoco import batch as mjbatch  # noqa: E402
from tensordict import TensorDict, TensorDictBase  # noqa: E402
from torchrl.data import Bounded, Composite, Unbounded  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402

__all__ = [
    "CONTROL_PERIOD",
    "CONTROL_SUBSTEPS",
    "COST_CAP",
    "COST_WEIGHT",
    "DISTANCE_SCALE",
    "JOINT_NAMES",
    "TASKS",
    "HumanoidReachEnv",
    "MODELS",
    "ReachTask",
    "THESIS_COST_WEIGHT",
    "balanced_cost_weight",
    "SimulationUnstableError",
    "closest_configuration",
    "hand_positions",
    "load_model",
    "model_path",
]

#: The 9 joints of §4.3.3, in the thesis' order; every observation and action lists its task's
#: joints in this order.
JOINT_NAMES: tuple[str, ...] = (
    "right_shoulder_pitch",
    "right_shoulder_roll",
    "right_elbow_pitch",
    "left_shoulder_pitch",
    "left_shoulder_roll",
    "left_elbow_pitch",
    "waist_yaw",
    "torso_roll",
    "torso_pitch",
)

#: Physics steps (5 ms each, the model's timestep) per control step: a 50 ms control period.
CONTROL_SUBSTEPS = 10
#: The control period [s]: ``CONTROL_SUBSTEPS`` × the model's 5 ms timestep. Observed velocities
#: are in rad per control period.
CONTROL_PERIOD = 0.05
#: rₜ = exp(−DISTANCE_SCALE·dₜ) − k₂·min{cₜ, COST_CAP} (thesis: k₁ = 1, 10, k₂, 10000).
DISTANCE_SCALE = 10.0
#: The thesis' k₂ = 0.0005, of the ``"original"`` model. With our cost unit it makes the cost
#: term 14 to 610 times the distance term for Θ ~ N(0, I) (see ``MODELS``).
THESIS_COST_WEIGHT = 0.0005
COST_WEIGHT = THESIS_COST_WEIGHT  # the name of earlier releases
COST_CAP = 10000.0
#: ``"balanced"`` (the default): the state in fractions of each joint's range and k₂ of the task
#: (``ReachTask.cost_weight``), both by rules stated in the module docstring; ``"original"``: the
#: state in radians and k₂ = 0.0005, the model of the first reproduction (docs/reaching.md).
MODELS = ("balanced", "original")

_HAND_SITE = "right_hand"
_TARGET_SITE = "target"


@dataclass(frozen=True)
class ReachTask:
    """A reaching task: its active joints (in ``JOINT_NAMES`` order), its target [m, world] and
    the k₂ of its ``"balanced"`` reward (see :func:`balanced_cost_weight`)."""

    name: str
    joints: tuple[str, ...]
    target: tuple[float, float, float]
    cost_weight: float = THESIS_COST_WEIGHT


_FAR_TARGET = (0.68, 0.02, 1.25)
TASKS: dict[str, ReachTask] = {
    # In the sagittal plane of the right shoulder (0, -0.19, 1.40), 0.56 m from it: reached with
    # the shoulder pitched forward about 60° and the elbow bent about 40°.
    "reach-2dof": ReachTask(
        "reach-2dof", ("right_shoulder_pitch", "right_elbow_pitch"), (0.55, -0.19, 1.30), 1.6e-4
    ),
    # 0.727 m from the right shoulder, beyond the straight arm's 0.63 m (so no configuration of
    # the arm alone comes within 9 cm); turning the waist left brings the shoulder forward.
    "reach-4dof": ReachTask(
        "reach-4dof",
        ("right_shoulder_pitch", "right_shoulder_roll", "right_elbow_pitch", "waist_yaw"),
        _FAR_TARGET,
        1.8e-6,
    ),
    "reach-9dof": ReachTask("reach-9dof", JOINT_NAMES, _FAR_TARGET, 1.2e-6),
}


def balanced_cost_weight(
    task: str | ReachTask,
    draws: int = 512,
    horizon: int = 100,
    gamma: float = 0.9,
    seed: int = 0,
    digits: int | None = 2,
    model: str = "balanced",
) -> float:
    """§4.3.3's rule for k₂, measured: the k₂ that makes the two terms of the reward equal in mean.

    "In order to keep the value of exp(−10 dₜ) and cₜ in the reward function to the same order of
    magnitude, we need to choose k₁ and k₂ reasonably." With k₁ = 1, k₂ is the ratio of the means
    over ``draws`` linear policies Θ ~ N(0, I) (the thesis' start, η₀ ~ N(0, 1), drawn from
    ``torch.Generator().manual_seed(seed)``) of the discounted sums Σₜ γᵗ exp(−10 dₜ) and
    Σₜ γᵗ min{cₜ, 10000}, over episodes of ``horizon`` steps from the initial pose; rounded to
    ``digits`` significant figures (``None``: not rounded). ``TASKS`` ships the values this gives
    with the defaults; ``tests/envs/test_humanoid_reward.py`` recomputes them.
    """
    task = _task(task)
    env = HumanoidReachEnv(task, num_envs=draws, dtype=torch.float64, model=model)
    k = len(task.joints)
    gen = torch.Generator().manual_seed(seed)
    theta = torch.randn(draws, 2 * k, k, generator=gen, dtype=torch.float64)
    td = env.rollout_linear(theta, horizon)
    discount = gamma ** torch.arange(horizon, dtype=torch.float64)
    distance_term = (torch.exp(-DISTANCE_SCALE * td["next", "distance"][..., 0]) * discount).sum(-1).mean()
    cost_term = (td["next", "control_cost"][..., 0].clamp(max=COST_CAP) * discount).sum(-1).mean()
    ratio = float(distance_term / cost_term)
    return ratio if digits is None else float(f"{ratio:.{digits}g}")


def model_path() -> Path:
    """Path of the shipped MJCF model (``pgpe_rl/envs/assets/upper_body.xml``)."""
    return Path(str(resources.files("pgpe_rl.envs") / "assets" / "upper_body.xml"))


def _task(task: str | ReachTask) -> ReachTask:
    if isinstance(task, ReachTask):
        return task
    if task not in TASKS:
        raise ValueError(f"task: unknown task {task!r}; known: {sorted(TASKS)}")
    return TASKS[task]


def load_model(task: str | ReachTask | None = None) -> mujoco.MjModel:
    """Compile the upper-body model, for a task or (``None``) with all 9 joints.

    For a task, the joints not in ``task.joints`` and their actuators are deleted, which welds
    their bodies at the initial pose, and the target site is moved to ``task.target``.
    """
    spec = mujoco.MjSpec.from_file(str(model_path()))
    if task is not None:
        task = _task(task)
        unknown = set(task.joints) - set(JOINT_NAMES)
        if unknown:
            raise ValueError(f"task {task.name}: unknown joints {sorted(unknown)}")
        for name in JOINT_NAMES:
            if name not in task.joints:
                spec.delete(spec.actuator(name))
                spec.delete(spec.joint(name))
        spec.site(_TARGET_SITE).pos = np.asarray(task.target, dtype=np.float64)
    return spec.compile()


def hand_positions(model: mujoco.MjModel, qpos: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """World position of the right-hand site for each row of ``qpos`` (``[M, nq]`` → ``[M, 3]``).

    Forward kinematics by MuJoCo itself (``mj_kinematics`` through a batch), for grid searches.
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos: expected shape [M, {model.nq}], got {list(qpos.shape)}")
    hand = model.site(_HAND_SITE).id
    out = np.empty((len(qpos), 3))
    for start in range(0, len(qpos), chunk):
        rows = qpos[start : start + chunk]
        sims = mjbatch.Batch(model, len(rows), 0)
        site_xpos = sims.bind("site_xpos")  # bound before the call that computes it
        sims.bind("qpos")[:] = rows
        sims.forward(stage=mujoco.mjtStage.mjSTAGE_POS)
        out[start : start + len(rows)] = site_xpos[:, hand]
    return out


def closest_configuration(
    model: mujoco.MjModel,
    target: Sequence[float] | np.ndarray,
    points: int | None = None,
    rounds: int = 6,
    free: Sequence[int] | None = None,
    held: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """Joint angles (``[nq]``) within the joint limits that bring the hand closest to ``target``.

    A coarse-to-fine grid search: a grid of ``points`` angles per joint over the full ranges,
    then ``rounds`` grids around the best point, each half as wide. Returns the best angles and
    their hand–target distance [m] (an upper bound on the true minimum).

    ``free``: the qpos indices searched (default: every joint); the others stay at ``held``
    (``[nq]``, default the initial pose 0), e.g. how close the arm alone could come with the
    trunk where an episode left it.
    """
    target = np.asarray(target, dtype=np.float64)
    free = list(range(model.nq)) if free is None else list(free)
    held = np.zeros(model.nq) if held is None else np.asarray(held, dtype=np.float64)
    lo, hi = model.jnt_range[free, 0].copy(), model.jnt_range[free, 1].copy()
    if points is None:  # about 2·10⁵ configurations per round
        points = max(3, int(2e5 ** (1.0 / len(free))))
    best, best_d = held.copy(), math.inf
    width = hi - lo
    centre = (lo + hi) / 2
    for _ in range(rounds + 1):
        start = np.maximum(lo, centre - width / 2)
        stop = np.minimum(hi, centre + width / 2)
        axes = [np.linspace(start[j], stop[j], points) for j in range(len(free))]
        grid = np.repeat(held[None], points ** len(free), 0)
        grid[:, free] = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(free))
        d = np.linalg.norm(hand_positions(model, grid) - target, axis=1)
        i = int(np.argmin(d))
        if d[i] < best_d:
            best, best_d = grid[i].copy(), float(d[i])
        centre, width = best[free], width / 2
    return best, best_d


class SimulationUnstableError(RuntimeError):
    """A simulation of the batch became unstable.

    ``episode`` is its batch index, ``step`` the index of the failing step since the episode's
    reset (0: the first step); the message names both, the cause and the last action.
    """

    def __init__(self, message: str, episode: int, step: int) -> None:
        super().__init__(message)
        self.episode = episode
        self.step = step


_WARNING_NAMES = [mujoco.mjtWarning(i).name for i in range(mujoco.mjtWarning.mjNWARNING.value)]


class HumanoidReachEnv(EnvBase):
    """Batched upper-body reaching (thesis §4.3.3): ``num_envs`` episodes of one task.

    Args:
        task: ``"reach-2dof"``, ``"reach-4dof"``, ``"reach-9dof"`` (see ``TASKS``) or a
            :class:`ReachTask`.
        num_envs: N, the number of parallel episodes (the batch size).
        num_threads: threads of the MuJoCo batch (results do not depend on it); ``None`` picks
            one thread per 32 episodes, at most the machine's CPUs.
        init_noise: standard deviation [rad] of Gaussian noise added to the initial angles
            (clipped to the joint limits); 0, the thesis' fixed initial pose, by default.
        dtype: floating dtype of observations, actions and rewards.

    Keys: ``"observation"`` ``[N, 2k]`` (angles [rad], then velocities [rad per step], in
    ``task.joints`` order),
    ``"action"`` ``[N, k]`` (target angles from the range centres), ``"reward"`` ``[N, 1]``, and
    for diagnostics ``"distance"`` (dₜ [m]) and ``"control_cost"`` (cₜ [N m]²), ``[N, 1]`` each.
    """

    def __init__(
        self,
        task: str | ReachTask = "reach-2dof",
        num_envs: int = 3,
        *,
        num_threads: int | None = None,
        init_noise: float = 0.0,
        model: str = "balanced",
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
    ) -> None:
        if model not in MODELS:
            raise ValueError(f"model: expected one of {list(MODELS)}, got {model!r}")
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs: expected an integer >= 1, got {num_envs!r}")
        if not init_noise >= 0.0:
            raise ValueError(f"init_noise: expected a value >= 0, got {init_noise!r}")
        if num_threads is not None and num_threads < 0:
            raise ValueError(f"num_threads: expected >= 0 or None, got {num_threads!r}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.task = _task(task)
        self.model = load_model(self.task)
        self.num_envs = num_envs
        self.init_noise = float(init_noise)
        self.model_variant = model
        #: k₂ of the reward rₜ = exp(−10 dₜ) − k₂ min{cₜ, 10000}
        self.cost_weight = self.task.cost_weight if model == "balanced" else THESIS_COST_WEIGHT
        self._dtype = dtype
        if num_threads is None:
            num_threads = min(os.cpu_count() or 1, max(1, num_envs // 32))
        self._sims = mjbatch.Batch(self.model, num_envs, num_threads)
        period = CONTROL_SUBSTEPS * self.model.opt.timestep
        if not math.isclose(period, CONTROL_PERIOD):
            raise ValueError(
                f"model timestep {self.model.opt.timestep}: {CONTROL_SUBSTEPS} substeps make a "
                f"control period of {period} s, not {CONTROL_PERIOD} s"
            )

        m = self.model
        joints = [m.joint(name) for name in self.task.joints]
        self._qadr = np.array([j.qposadr[0] for j in joints])
        self._dadr = np.array([j.dofadr[0] for j in joints])
        self._act = np.array([m.actuator(name).id for name in self.task.joints])
        self.joint_low = np.array([j.range[0] for j in joints])
        self.joint_high = np.array([j.range[1] for j in joints])
        #: where target angles (actions) are measured from: the centre of each joint's range
        self.action_origin = (self.joint_low + self.joint_high) / 2
        #: observation = (angles, velocities per control step) × this, ``[2k]``: 1 / each joint's
        #: range ("balanced": fractions of the range) or 1 ("original": radians)
        joint_range = self.joint_high - self.joint_low
        unit = 1.0 / joint_range if model == "balanced" else np.ones_like(joint_range)
        self.observation_scale = np.concatenate([unit, unit])
        self._hand = m.site(_HAND_SITE).id
        self.target = np.array(m.site(_TARGET_SITE).pos, dtype=np.float64)

        self._qpos = self._sims.bind("qpos")
        self._qvel = self._sims.bind("qvel")
        self._ctrl = self._sims.bind("ctrl")
        self._site_xpos = self._sims.bind("site_xpos")
        self._record = {"actuator_force": np.zeros((num_envs, CONTROL_SUBSTEPS, m.nu))}
        self._saved_state = np.empty_like(self._sims.state)
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._rng = torch.Generator()
        self._rng.manual_seed(int(torch.randint(0, 2**62, (), dtype=torch.int64)))

        k = len(joints)
        n = (num_envs,)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*n, 2 * k), dtype=dtype, device=self.device),
            distance=Unbounded(shape=(*n, 1), dtype=dtype, device=self.device),
            control_cost=Unbounded(shape=(*n, 1), dtype=dtype, device=self.device),
            shape=n,
            device=self.device,
        )
        half_range = torch.as_tensor(self.joint_high - self.action_origin, dtype=dtype)
        self.action_spec = Bounded(
            low=(-half_range).expand(*n, k).clone(),
            high=half_range.expand(*n, k).clone(),
            shape=(*n, k),
            dtype=dtype,
            device=self.device,
        )
        self.reward_spec = Unbounded(shape=(*n, 1), dtype=dtype, device=self.device)

    # -- TorchRL hooks -------------------------------------------------------------------------

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
        self._rng.manual_seed(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        ids = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs).cpu().numpy()
            ids = np.flatnonzero(mask)
        reset = np.arange(self.num_envs) if ids is None else ids
        if len(reset):
            self._sims.reset(ids)
        if self.init_noise > 0.0 and len(reset):
            shape = (len(reset), len(self._qadr))
            noise = torch.randn(shape, generator=self._rng, dtype=torch.float64).numpy()
            angles = np.clip(self.init_noise * noise, self.joint_low, self.joint_high)
            rows = self._qpos[reset]
            rows[:, self._qadr] = angles
            self._qpos[reset] = rows
            self._sims.forward(reset, stage=mujoco.mjtStage.mjSTAGE_POS)
        # the servos start holding the initial pose
        rows, cols = reset[:, None], self._qadr[None, :]
        self._ctrl[rows, self._act[None, :]] = self._qpos[rows, cols]
        self._steps[reset] = 0
        obs = self._observation()
        self._check_finite_state(obs, step=0)
        return self._output(obs, self._distance(), np.zeros(self.num_envs), reward=None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().to("cpu", torch.float64).numpy()
        if action.shape != self._ctrl[:, self._act].shape:
            raise ValueError(
                f"{self.task.name}: action of shape {list(action.shape)}, expected "
                f"{[self.num_envs, len(self._act)]} (joints {list(self.task.joints)})"
            )
        bad = ~np.isfinite(action).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"{self.task.name}: non-finite action at episode {i}, step {self._steps[i]}: "
                f"{action[i].tolist()} (joints {list(self.task.joints)})"
            )
        np.copyto(self._saved_state, self._sims.state)
        target = np.clip(action + self.action_origin, self.joint_low, self.joint_high)
        self._ctrl[:, self._act] = target
        try:
            self._sims.rollout(CONTROL_SUBSTEPS, record=("actuator_force",), out=self._record)
            self._sims.forward(stage=mujoco.mjtStage.mjSTAGE_POS)
        except mjbatch.SimulationError as err:
            i = int(err.ids[0])
            self._restore()
            raise SimulationUnstableError(
                f"{self.task.name}: MuJoCo error in episode {i} at step {self._steps[i]}: "
                f"{self._sims.error(i) or err}; last action {action[i].tolist()}",
                episode=i,
                step=int(self._steps[i]),
            ) from err
        warned = self._sims.warning[:, :, 1].any(axis=1)
        if warned.any():
            i = int(np.flatnonzero(warned)[0])
            kinds = [
                f"{_WARNING_NAMES[w]} (index {self._sims.warning[i, w, 0]})"
                for w in np.flatnonzero(self._sims.warning[i, :, 1])
            ]
            self._restore()
            raise SimulationUnstableError(
                f"{self.task.name}: unstable simulation in episode {i} at step {self._steps[i]}: "
                f"MuJoCo warning {', '.join(kinds)}; last action {action[i].tolist()}",
                episode=i,
                step=int(self._steps[i]),
            )
        obs = self._observation()
        self._check_finite_state(obs, step=None, action=action)
        torque = self._record["actuator_force"][:, :, self._act]
        cost = np.einsum("nsj,nsj->n", torque, torque) / CONTROL_SUBSTEPS
        distance = self._distance()
        reward = np.exp(-DISTANCE_SCALE * distance) - self.cost_weight * np.minimum(cost, COST_CAP)
        self._steps += 1
        return self._output(obs, distance, cost, reward)

    # -- helpers -------------------------------------------------------------------------------

    def _observation(self) -> np.ndarray:
        velocity = self._qvel[:, self._dadr] * CONTROL_PERIOD  # rad per control step
        return np.concatenate([self._qpos[:, self._qadr], velocity], axis=1) * self.observation_scale

    def _distance(self) -> np.ndarray:
        return np.linalg.norm(self._site_xpos[:, self._hand] - self.target, axis=1)

    def _check_finite_state(
        self, obs: np.ndarray, step: int | None, action: np.ndarray | None = None
    ) -> None:
        bad = ~np.isfinite(obs).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            at = self._steps[i] if step is None else step
            last = "" if action is None else f"; last action {action[i].tolist()}"
            if action is not None:
                self._restore()
            raise SimulationUnstableError(
                f"{self.task.name}: non-finite state in episode {i} at step {at}: "
                f"observation {obs[i].tolist()}{last}",
                episode=i,
                step=int(at),
            )

    def _restore(self) -> None:
        """Put every simulation back to its state before the failed step."""
        np.copyto(self._sims.state, self._saved_state)
        self._sims.warning[...] = 0
        self._sims.forward(stage=mujoco.mjtStage.mjSTAGE_POS)

    def _output(
        self, obs: np.ndarray, distance: np.ndarray, cost: np.ndarray, reward: np.ndarray | None
    ) -> TensorDict:
        dtype, n = self._dtype, self.num_envs
        out = {
            "observation": torch.from_numpy(obs).to(dtype),
            "distance": torch.from_numpy(distance).to(dtype).view(n, 1),
            "control_cost": torch.from_numpy(cost).to(dtype).view(n, 1),
            "done": torch.zeros(n, 1, dtype=torch.bool),
            "terminated": torch.zeros(n, 1, dtype=torch.bool),
        }
        if reward is not None:
            out["reward"] = torch.from_numpy(reward).to(dtype).view(n, 1)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    # -- for pictures, recipes and tests -------------------------------------------------------

    @property
    def sims(self) -> mjbatch.Batch:
        """The MuJoCo batch (simulation i is episode i). Writing its state bypasses the checks."""
        return self._sims

    @property
    def deterministic(self) -> bool:
        """True without initial noise: an episode is then a function of the actions alone (the
        train loop runs the mean policy's test episode once, not once per test episode)."""
        return self.init_noise == 0.0

    @property
    def steps(self) -> np.ndarray:
        """Steps taken by each episode since its reset, ``[N]`` (the step an error names)."""
        return self._steps.copy()

    def observation(self) -> torch.Tensor:
        """The current observation ``[N, 2k]``, as ``reset`` and ``step`` return it."""
        return torch.from_numpy(self._observation()).to(self._dtype)

    def qpos(self) -> np.ndarray:
        """A copy of the simulations' joint angles in the model's order, ``[N, nq]``."""
        return self._qpos.copy()

    def qpos_from_observation(self, observation: torch.Tensor | np.ndarray) -> np.ndarray:
        """The model's joint angles ``[..., nq]`` (to render) from observations ``[..., 2k]``."""
        obs = observation.detach().cpu().numpy() if torch.is_tensor(observation) else observation
        obs = np.asarray(obs, dtype=np.float64)
        qpos = np.zeros((*obs.shape[:-1], self.model.nq))
        k = len(self._qadr)
        qpos[..., self._qadr] = obs[..., :k] / self.observation_scale[:k]
        return qpos

    def rollout_linear(self, theta: torch.Tensor, steps: int) -> TensorDictBase:
        """The ``steps``-step episodes from a reset of the linear policies a = Θᵀs, one per env:
        ``theta`` ``[N, 2k, k]`` (N = ``num_envs``); returns the rollout TensorDict ``[N, steps]``.

        For scripts and rules that roll out gains directly (:func:`balanced_cost_weight`,
        ``scripts/reach_model_stats.py``, ``scripts/reach_search_diagnostics.py``); training
        collects through ``pgpe_rl.collectors``.
        """
        k = len(self._qadr)
        want = (self.num_envs, 2 * k, k)
        if tuple(theta.shape) != want:
            raise ValueError(f"theta: expected shape {list(want)} (num_envs, 2k, k), got {list(theta.shape)}")
        return self.rollout(steps, lambda td: td.set("action", torch.einsum("ni,nij->nj", td["observation"], theta)))

    def posture_theta(self, posture: Sequence[float] | np.ndarray) -> torch.Tensor:
        """A hand-designed Θ (``[2k, k]``) whose closed loop holds the joints at ``posture``.

        ``posture`` holds the active joints' angles (rad, ``task.joints`` order). The angle block
        is the rank-one Θ_qᵀ = (q* − centre) s*ᵀ / ‖s*‖², s* = q* × ``observation_scale`` the
        observed angles there, so that centre + Θᵀ(s*, 0) = q*. The velocity block is 0. Gravity makes the servos sag
        below their targets, so the reached posture is off by a few degrees unless ``posture``
        is corrected for it. Used for pictures and tests: a linear policy that reaches.
        """
        q = np.asarray(posture, dtype=np.float64)
        k = len(self._qadr)
        if q.shape != (k,):
            raise ValueError(f"posture: expected shape [{k}], got {list(q.shape)}")
        if not q @ q > 0:
            raise ValueError("posture: a linear policy cannot hold the initial pose (all 0)")
        theta = np.zeros((2 * k, k))
        s = q * self.observation_scale[:k]  # the observed angles at the posture
        theta[:k] = np.outer(s, q - self.action_origin) / (s @ s)
        return torch.as_tensor(theta, dtype=self._dtype)
