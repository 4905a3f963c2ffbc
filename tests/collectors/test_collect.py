"""θ-per-episode collection: routing, freshness of θ, engines, returns, records, faults."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import RewardSum

from pgpe_rl.collectors import (
    NonFiniteRolloutError,
    collect_gaussian,
    collect_linear,
    discounted_return,
)
from pgpe_rl.envs import (
    CartPoleKernels,
    CartPoleSwingUpEnv,
    IdentityFeatures,
    MountainCarEnv,
    MountainCarKernels,
    ToyEnv,
)
from pgpe_rl.estimators.reinforce import trajectory_statistics
from pgpe_rl.estimators.scores import hyper_log_prob, policy_log_prob

TASKS = [
    (ToyEnv, IdentityFeatures(1)),
    (CartPoleSwingUpEnv, CartPoleKernels()),
    (MountainCarEnv, MountainCarKernels()),
]


def assert_same_tensordict(a, b):
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert a[key].shape == b[key].shape and a[key].dtype == b[key].dtype, key
        assert torch.equal(a[key], b[key]), key


@pytest.mark.parametrize(("task", "features"), TASKS)
def test_fused_engine_equals_torchrl_rollout_bit_for_bit(task, features):
    m, n, horizon = 2, 3, 7
    theta = torch.randn(m, n, features.out_features)
    eta, tau = torch.zeros(m, features.out_features), torch.ones(m, features.out_features)
    runs = [
        collect_linear(task(m * n, seed=4), features, theta, horizon=horizon, gamma=0.9,
                       eta=eta, tau=tau, engine=engine)
        for engine in ("rollout", "fused")
    ]
    assert_same_tensordict(runs[0].trajectories, runs[1].trajectories)
    assert_same_tensordict(runs[0].records, runs[1].records)
    mu, sigma = torch.randn(m, features.out_features, 1), torch.ones(m, 1)
    runs = [
        collect_gaussian(task(m * n, seed=4), features, mu, sigma, horizon=horizon, gamma=0.9,
                         generator=torch.Generator().manual_seed(1), engine=engine)
        for engine in ("rollout", "fused")
    ]
    assert_same_tensordict(runs[0].trajectories, runs[1].trajectories)
    assert_same_tensordict(runs[0].records, runs[1].records)


@pytest.mark.parametrize("horizon", [10, 1])
@pytest.mark.parametrize("engine", ["rollout", "fused"])
def test_episode_n_runs_with_theta_n_in_one_batched_rollout(engine, horizon):
    """Toy, M = 3 trials × N = 4 episodes in one env of 12: a_t = θ[m, n] s_t everywhere, and the
    trajectories match the equations with the noise re-derived from the seed (T = 1 included)."""
    m, n, seed = 3, 4, 21
    theta = -torch.linspace(0.1, 1.9, m * n, dtype=torch.float64).view(m, n, 1)
    batch = collect_linear(ToyEnv(m * n, dtype=torch.float64, seed=seed), IdentityFeatures(1),
                           theta, horizon=horizon, gamma=0.9, engine=engine)
    traj = batch.trajectories
    assert traj.batch_size == (m, n, horizon)
    assert torch.equal(traj["action"], theta.unsqueeze(-2) * traj["observation"])
    g = torch.Generator().manual_seed(seed)
    s = torch.randn((m * n, 1), generator=g, dtype=torch.float64).view(m, n)
    ret = torch.zeros(m, n, dtype=torch.float64)
    for t in range(horizon):
        eps = torch.randn((m * n, 1), generator=g, dtype=torch.float64).view(m, n)
        a = theta[..., 0] * s
        torch.testing.assert_close(traj["observation"][..., t, 0], s)
        ret += 0.9**t * (torch.exp(-s**2 / 2 - a**2 / 2) + 1)
        s = s + a + 0.5 * eps
    torch.testing.assert_close(batch.returns, ret)


@pytest.mark.parametrize("engine", ["rollout", "fused"])
def test_no_stale_theta_between_collections(engine):
    """A second collection on the same env runs entirely with the new θ (TORCHRL_NOTES pitfall)."""
    env = ToyEnv(5, dtype=torch.float64, seed=0)
    theta1 = -torch.full((5, 1), 0.5, dtype=torch.float64)
    theta2 = -torch.linspace(1.0, 1.8, 5, dtype=torch.float64).view(5, 1)
    collect_linear(env, IdentityFeatures(1), theta1, horizon=6, gamma=0.9, engine=engine)
    second = collect_linear(env, IdentityFeatures(1), theta2, horizon=6, gamma=0.9, engine=engine)
    traj = second.trajectories
    assert torch.equal(traj["action"], theta2.unsqueeze(-2) * traj["observation"])
    assert not torch.isclose(traj["action"], theta1.unsqueeze(-2) * traj["observation"]).all()
    assert torch.equal(second.records["theta"], theta2)


def test_trials_in_one_rollout_equal_separate_runs_for_the_deterministic_task():
    """Mountain car is deterministic: [M, N] in one env of M·N = M envs of N, trial by trial."""
    m, n, horizon = 3, 4, 40
    theta = torch.randn(m, n, 12, generator=torch.Generator().manual_seed(0))
    joint = collect_linear(MountainCarEnv(m * n), MountainCarKernels(), theta, horizon=horizon,
                           gamma=0.95)
    for i in range(m):
        alone = collect_linear(MountainCarEnv(n), MountainCarKernels(), theta[i],
                               horizon=horizon, gamma=0.95)
        torch.testing.assert_close(joint.trajectories[i], alone.trajectories, rtol=0, atol=1e-6)
        torch.testing.assert_close(joint.returns[i], alone.returns, rtol=0, atol=1e-6)
    # permuting θ permutes the episodes
    perm = torch.randperm(m * n, generator=torch.Generator().manual_seed(1))
    shuffled = collect_linear(MountainCarEnv(m * n), MountainCarKernels(),
                              theta.view(m * n, 12)[perm], horizon=horizon, gamma=0.95)
    torch.testing.assert_close(shuffled.returns, joint.returns.view(-1)[perm], rtol=0, atol=1e-6)


def test_discounted_return():
    rewards = torch.rand(3, 2, 11, dtype=torch.float64)
    expected = sum(0.95**t * rewards[..., t] for t in range(11))
    torch.testing.assert_close(discounted_return(rewards, 0.95), expected, rtol=1e-14, atol=0)
    # layout does not change the bits
    transposed = rewards.transpose(0, 2).contiguous().transpose(0, 2)
    assert torch.equal(discounted_return(transposed, 0.95), discounted_return(rewards, 0.95))
    for gamma in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match="gamma"):
            discounted_return(rewards, gamma)


def test_linear_records_follow_the_design_schema():
    m, n, d = 2, 5, 12
    eta = torch.randn(m, d, dtype=torch.float64)
    tau = torch.rand(m, d, dtype=torch.float64) + 0.5
    theta = eta.unsqueeze(-2) + tau.unsqueeze(-2) * torch.randn(m, n, d, dtype=torch.float64)
    batch = collect_linear(MountainCarEnv(m * n), MountainCarKernels(), theta, horizon=40,
                           gamma=0.95, iteration=7, eta=eta, tau=tau)
    rec = batch.records
    assert rec.batch_size == (m, n)
    assert set(rec.keys()) == {"theta", "return", "sample_log_prob", "sampler_eta",
                               "sampler_tau", "iteration", "trajectory"}
    # the record's trajectory is the episode θ ran (in the env's dtype)
    assert set(rec["trajectory"].keys()) == {"observation", "action", "reward"}
    assert torch.equal(rec["trajectory", "observation"], batch.trajectories["observation"])
    assert torch.equal(rec["trajectory", "action"], batch.trajectories["action"])
    assert torch.equal(rec["trajectory", "reward"], batch.trajectories["next", "reward"][..., 0])
    assert rec["theta"].shape == (m, n, d) and rec["theta"].dtype == torch.float64
    assert torch.equal(rec["theta"], theta)
    assert rec["return"].shape == (m, n) and rec["return"].dtype == torch.float64
    assert torch.equal(rec["return"], batch.returns)
    assert rec["iteration"].dtype == torch.int64 and (rec["iteration"] == 7).all()
    assert torch.equal(rec["sampler_eta"], eta.unsqueeze(1).expand(m, n, d))
    assert torch.equal(rec["sampler_tau"], tau.unsqueeze(1).expand(m, n, d))
    torch.testing.assert_close(rec["sample_log_prob"], hyper_log_prob(theta, eta, tau))
    expected = discounted_return(batch.trajectories["next", "reward"][..., 0].double(), 0.95)
    torch.testing.assert_close(batch.returns, expected)
    # mountain car rewards are ±1: the return lies between the floor and the ceiling
    floor = -sum(0.95**t for t in range(40))
    assert (batch.returns >= floor - 1e-9).all() and (batch.returns <= -floor + 1e-9).all()


def test_gaussian_records_follow_the_design_schema():
    m, n, ell = 2, 3, 12
    mu = torch.randn(m, ell, 1, dtype=torch.float64)
    sigma = torch.full((m, 1), 0.7, dtype=torch.float64)
    batch = collect_gaussian(MountainCarEnv(m * n, dtype=torch.float64), MountainCarKernels(),
                             mu, sigma, horizon=40, gamma=0.95, iteration=2,
                             generator=torch.Generator().manual_seed(0))
    rec = batch.records
    assert set(rec.keys()) == {"features", "action", "return", "sample_log_prob", "sampler_mu",
                               "sampler_sigma", "iteration", "features_gram", "features_action",
                               "action_sq"}
    # the trajectory statistics of the REINFORCE loss, float64, those of the stored steps
    stats = trajectory_statistics(rec["action"], rec["features"])
    for key, want in zip(("features_gram", "features_action", "action_sq"), stats):
        assert rec[key].dtype == torch.float64 and torch.equal(rec[key], want), key
    assert rec["features"].shape == (m, n, 40, ell) and rec["action"].shape == (m, n, 40, 1)
    assert rec["sampler_mu"].shape == (m, n, ell, 1) and rec["sampler_sigma"].shape == (m, n, 1)
    # features are φ of the observations the actions were taken in
    torch.testing.assert_close(rec["features"], MountainCarKernels()(
        batch.trajectories["observation"]))
    # the trajectory's log-density under the behaviour policy, recomputed from the record
    logp = policy_log_prob(rec["action"], rec["features"], mu, sigma).sum(-1)
    torch.testing.assert_close(rec["sample_log_prob"], logp)
    # actions are recorded unclipped (the env clips the force to ±0.3)
    assert rec["action"].abs().max() > 0.3


class _NaNToy(ToyEnv):
    """Injects a NaN reward into episode 2 at decision step 3."""

    def _reset(self, tensordict=None, **kwargs):
        self.steps = 0
        return super()._reset(tensordict, **kwargs)

    def fused_rollout(self, max_steps, actor):
        self.steps = 0
        return super().fused_rollout(max_steps, actor)

    def _transition(self, state, action):
        nxt, reward = super()._transition(state, action)
        if self.steps == 3:
            reward = reward.clone()
            reward[2] = float("nan")
        self.steps += 1
        return nxt, reward


@pytest.mark.parametrize("engine", ["rollout", "fused"])
def test_nan_reward_names_iteration_episode_step_and_action(engine):
    theta = -torch.full((2, 3, 1), 0.5)
    with pytest.raises(NonFiniteRolloutError) as info:
        collect_linear(_NaNToy(6, seed=0), IdentityFeatures(1), theta, horizon=8, gamma=0.9,
                       iteration=11, engine=engine)
    err = info.value
    assert (err.iteration, err.episode, err.step) == (11, (0, 2), 3)
    assert err.key == ("next", "reward") and math.isnan(err.value)
    msg = str(err)
    for part in ["iteration 11", "episode 2", "[0, 2]", "step 3 of 8", "last action"]:
        assert part in msg, (part, msg)
    assert err.last_action is not None and len(err.last_action) == 1


def test_unclamped_divergence_is_reported_not_returned():
    theta = torch.tensor([[-0.5], [9.0]])  # episode 1: |s| ~ 10^t overflows float32 by t = 39
    with pytest.raises(NonFiniteRolloutError, match="episode 1") as info:
        collect_linear(ToyEnv(2, state_bound=None, seed=0), IdentityFeatures(1), theta,
                       horizon=50, gamma=0.9, iteration=3)
    assert info.value.iteration == 3 and info.value.episode == (1,)
    # the first non-finite value: the step where |s| first overflows, recomputed here
    g = torch.Generator().manual_seed(0)
    s = torch.randn((2, 1), generator=g)[1, 0]
    for t in range(50):
        s = s + 9.0 * s + 0.5 * torch.randn((2, 1), generator=g)[1, 0]
        if not torch.isfinite(s):
            break
    assert info.value.step == t
    # with the default clamp the same θ gives finite returns
    ok = collect_linear(ToyEnv(2, seed=0), IdentityFeatures(1), theta, horizon=50, gamma=0.9)
    assert torch.isfinite(ok.returns).all()


class _PlainEnv(EnvBase):
    """A minimal batched EnvBase that is not a pgpe_rl task: s' = s + a, r = −s'², terminates
    episode 0 at step ``stop`` if given."""

    def __init__(self, n, stop=None):
        super().__init__(batch_size=torch.Size([n]))
        self.observation_spec = Composite(observation=Unbounded((n, 2)), shape=(n,))
        self.action_spec = Unbounded((n, 1))
        self.reward_spec = Unbounded((n, 1))
        self.stop, self.t = stop, 0

    def _set_seed(self, seed):
        pass

    def _reset(self, td=None, **kwargs):
        self.t = 0
        obs = torch.arange(self.batch_size[0] * 2.0).view(-1, 2)
        return TensorDict({"observation": obs}, self.batch_size)

    def _step(self, td):
        self.t += 1
        obs = td["observation"] + td["action"]
        done = torch.zeros(self.batch_size[0], 1, dtype=torch.bool)
        if self.stop is not None and self.t == self.stop:
            done[0] = True
        return TensorDict({"observation": obs, "reward": -obs[:, :1] ** 2, "done": done},
                          self.batch_size)


def test_any_batched_envbase_goes_through_env_rollout():
    theta = torch.tensor([[[1.0, 0.0], [0.0, -1.0]]])  # [B=1, N=2, d=2]
    batch = collect_linear(_PlainEnv(2), IdentityFeatures(2), theta, horizon=3, gamma=1.0)
    obs = batch.trajectories["observation"][0]
    expected = (obs * theta[0, :, None]).sum(-1)
    torch.testing.assert_close(batch.trajectories["action"][0, ..., 0], expected)
    with pytest.raises(ValueError, match="fused"):
        collect_linear(_PlainEnv(2), IdentityFeatures(2), theta, horizon=3, gamma=1.0,
                       engine="fused")
    # a transformed task env is not fusable either, and still works through env.rollout
    env = TransformedEnv(ToyEnv(2, seed=0), RewardSum())
    out = collect_linear(env, IdentityFeatures(1), -torch.ones(2, 1), horizon=4, gamma=0.9)
    assert "episode_reward" in out.trajectories.keys()


def test_an_env_that_terminates_early_is_refused():
    with pytest.raises(ValueError, match="episode 0 signalled done at step 1 of 4"):
        collect_linear(_PlainEnv(2, stop=2), IdentityFeatures(2), torch.zeros(2, 2), horizon=4,
                       gamma=0.9)
    # the shortest horizon with a step before the last (a check from T = 3 on passed at T = 2)
    with pytest.raises(ValueError, match="episode 0 signalled done at step 0 of 2"):
        collect_linear(_PlainEnv(2, stop=1), IdentityFeatures(2), torch.zeros(2, 2), horizon=2,
                       gamma=0.9)
    # done at the last step is the horizon's own end, not an early one
    out = collect_linear(_PlainEnv(2, stop=2), IdentityFeatures(2), torch.zeros(2, 2), horizon=2,
                         gamma=0.9)
    assert out.returns.shape == (2,)


def test_argument_errors():
    env = MountainCarEnv(6)
    feats = MountainCarKernels()
    with pytest.raises(ValueError, match=r"d = ℓ·k = 12·1 = 12"):
        collect_linear(env, feats, torch.zeros(6, 5), horizon=5, gamma=0.9)
    with pytest.raises(ValueError, match=r"needs an env of 8 episodes"):
        collect_linear(env, feats, torch.zeros(2, 4, 12), horizon=5, gamma=0.9)
    with pytest.raises(ValueError, match="gamma"):
        collect_linear(env, feats, torch.zeros(6, 12), horizon=5, gamma=0.0)
    with pytest.raises(ValueError, match="horizon"):
        collect_linear(env, feats, torch.zeros(6, 12), horizon=0, gamma=0.9)
    with pytest.raises(ValueError, match="NaN"):
        collect_linear(env, feats, torch.full((6, 12), float("nan")), horizon=5, gamma=0.9)
    with pytest.raises(ValueError, match="eta and tau"):
        collect_linear(env, feats, torch.zeros(6, 12), horizon=5, gamma=0.9,
                       eta=torch.zeros(12), tau=torch.ones(3))
    with pytest.raises(ValueError, match="engine"):
        collect_linear(env, feats, torch.zeros(6, 12), horizon=5, gamma=0.9, engine="fast")
    with pytest.raises(ValueError, match="cannot be split into 4 trials"):
        collect_gaussian(env, feats, torch.zeros(4, 12, 1), torch.ones(4, 1), horizon=5,
                         gamma=0.9)


def test_single_trial_gaussian_collection():
    """*B = (): mu [ℓ, k], sigma [k], records [N]."""
    mu, sigma = torch.zeros(1, 1, dtype=torch.float64), torch.ones(1, dtype=torch.float64)
    batch = collect_gaussian(ToyEnv(4, dtype=torch.float64, seed=0), IdentityFeatures(1), mu,
                             sigma, horizon=5, gamma=0.9,
                             generator=torch.Generator().manual_seed(0))
    assert batch.records.batch_size == (4,) and batch.trajectories.batch_size == (4, 5)
    assert batch.records["sampler_mu"].shape == (4, 1, 1)
    logp = policy_log_prob(batch.records["action"], batch.records["features"], mu, sigma)
    torch.testing.assert_close(batch.records["sample_log_prob"], logp.sum(-1))


def test_mismatched_action_and_observation_dtypes_are_refused():
    class Mixed(_PlainEnv):
        def __init__(self, n):
            super().__init__(n)
            self.action_spec = Unbounded((n, 1), dtype=torch.float64)

    with pytest.raises(ValueError, match="action dtype torch.float64 differs"):
        collect_linear(Mixed(2), IdentityFeatures(2), torch.zeros(2, 2), horizon=3, gamma=0.9)


def test_seeded_collections_are_bit_identical_and_seeds_matter():
    theta = torch.randn(2, 3, 20, generator=torch.Generator().manual_seed(0))

    def run(seed):
        return collect_linear(CartPoleSwingUpEnv(6, seed=seed), CartPoleKernels(), theta,
                              horizon=10, gamma=0.9)

    a, b, c = run(5), run(5), run(6)
    assert_same_tensordict(a.trajectories, b.trajectories)
    assert torch.equal(a.returns, b.returns)
    assert not torch.equal(a.returns, c.returns)


def test_records_keep_their_sampler_when_the_parameters_are_stepped_in_place():
    """The records' ρ′ (and (M, σ)) are copies: the optimizer steps η, τ (M, σ) in place after the
    collection, and records kept outside the store (a concatenation of past batches for the
    mixture proposal, a remap) must still hold the sampler that drew their θ. Before session 43
    they were views of the tensors passed in and moved with every step."""
    m, n, d = 2, 4, 12
    eta = torch.randn(m, d, dtype=torch.float64)
    tau = torch.rand(m, d, dtype=torch.float64) + 0.5
    eta0, tau0 = eta.clone(), tau.clone()
    theta = eta.unsqueeze(-2) + tau.unsqueeze(-2) * torch.randn(m, n, d, dtype=torch.float64)
    rec = collect_linear(MountainCarEnv(m * n), MountainCarKernels(), theta, horizon=10, gamma=0.95,
                         eta=eta, tau=tau).records
    eta.add_(1.0), tau.mul_(2.0)  # what opt.step() and clamp_tau_() do to the parameters
    assert torch.equal(rec["sampler_eta"], eta0.unsqueeze(1).expand(m, n, d))
    assert torch.equal(rec["sampler_tau"], tau0.unsqueeze(1).expand(m, n, d))
    torch.testing.assert_close(rec["sample_log_prob"], hyper_log_prob(rec["theta"], rec["sampler_eta"][:, 0], rec["sampler_tau"][:, 0]))

    mu, sigma = torch.randn(m, 12, 1, dtype=torch.float64), torch.full((m, 1), 0.7, dtype=torch.float64)
    mu0, sigma0 = mu.clone(), sigma.clone()
    rec = collect_gaussian(MountainCarEnv(m * n, dtype=torch.float64), MountainCarKernels(), mu, sigma, horizon=10,
                           gamma=0.95, generator=torch.Generator().manual_seed(0)).records
    mu.add_(1.0), sigma.mul_(2.0)
    assert torch.equal(rec["sampler_mu"], mu0.unsqueeze(1).expand(m, n, 12, 1))
    assert torch.equal(rec["sampler_sigma"], sigma0.unsqueeze(1).expand(m, n, 1))
