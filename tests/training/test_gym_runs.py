"""``pgpe-train env=gym``: a Gymnasium task whose episodes end early, from the CLI's config.

Before: ``env=gym_pendulum env.gym_id=InvertedPendulum-v5`` stopped with a dtype error, then with
"episode 0 signalled done at step 7 of 1000: pgpe_rl collects fixed-length episodes"; no linear
policy with a bias could be set, and actions were not clipped (MountainCarContinuous charged its
cost on the unclipped action).
"""

from __future__ import annotations

import math
import os

import pytest
import torch

pytest.importorskip("gymnasium", reason="the gym extra (part of the test extra) is not installed")

from pgpe_rl.checkpoint import latest_checkpoint  # noqa: E402
from pgpe_rl.config import ConfigError, validate  # noqa: E402
from pgpe_rl.train import check_config, train  # noqa: E402

from ._util import compose_cfg, same_state  # noqa: E402

PENDULUM = ("env=gym", "env.id=InvertedPendulum-v5", "env.horizon=200", "trials=2", "episodes=6", "eval_episodes=2",
            "logger.progress=false", "logger.plot=false", "logger.tensorboard=false")


def test_inverted_pendulum_trains_with_episodes_that_end_early(tmp_path):
    res = train(compose_cfg(*PENDULUM, "iterations=4", "algo=iw_pgpe_ob_plus", "store.keep_trajectories=true"), run_dir=str(tmp_path))
    # φ(s) = [s, 1] (features=auto is identity_bias for env=gym): d = (4 + 1) · 1
    assert res.params["eta"].shape == (2, 5)
    assert bool((res.params["eta"] != 0).any(-1).all())  # every trial left env=gym's η₀ = 0
    # a reward of 1 per step survived: the returns count the steps before the pole fell
    assert torch.isfinite(res.expected_return).all() and res.expected_return.shape == (5, 2)
    assert float(res.expected_return.min()) >= 1.0 and float(res.expected_return.max()) < 200
    ckpt = latest_checkpoint(str(tmp_path))
    lengths = [v for tag, _, v in ckpt["history"] if tag == "train/episode_length"]
    assert len(lengths) == 4 and all(1 <= v < 200 for v in lengths)  # every episode ended before T
    # the records reused by IW-PGPE-OB carry their length and a mask of the steps taken
    store = ckpt["store"]["data"]
    length = store["length"]
    mask = store["trajectory"]["mask"]
    assert torch.equal(mask.sum(-1), length)


@pytest.mark.parametrize("env, expected", [("gym", 10), ("torchrl", 10), ("gym_pendulum", 10),
                                           ("mountain_car", 100), ("reach_2dof", 100)])
def test_episode_envs_evaluate_on_10_test_episodes_and_the_thesis_tasks_on_100(env, expected):
    """configs/env/gym.yaml (and torchrl, gym_pendulum) sets the top-level eval_episodes to 10:
    at trials=10 the thesis' 100 made 2000 test episodes per evaluation against 100 training ones.
    The command line still wins, and the thesis' tasks keep their protocol's 100."""
    make = ("env.make=pgpe_rl.envs.examples:point",) if env == "torchrl" else ()
    cfg = compose_cfg(f"env={env}", *make)
    assert cfg.eval_episodes == expected
    assert compose_cfg(f"env={env}", *make, "eval_episodes=37").eval_episodes == 37


def test_a_gym_run_starts_from_the_tasks_start_unless_the_algo_sets_one(tmp_path):
    """env=gym's start (configs/env/gym.yaml, docs/gym.md): η₀ = 0 and τ₀ = 0.5·h/√ℓ per coordinate
    of the linear policy (InvertedPendulum: h = 3, ℓ = 5), not the thesis' η₀ ~ N(0, I), τ₀ = 1,
    which algo.explore still sets where asked; a network keeps env.default_tau0."""
    cfg = compose_cfg(*PENDULUM, "iterations=0")
    assert (cfg.env.default_tau0, cfg.env.default_eta0_std, cfg.env.tau0_action_fraction) == (0.3, 0.0, 0.5)
    res = train(cfg, run_dir=str(tmp_path / "task"))
    assert not res.params["eta"].any() and res.params["eta"].shape == (2, 5)
    assert torch.equal(res.params["tau"], torch.full_like(res.params["tau"], 0.5 * 3.0 / 5**0.5))
    res = train(compose_cfg(*PENDULUM, "iterations=0", "algo.explore.tau0=1", "algo.explore.eta0_std=1"), run_dir=str(tmp_path / "algo"))
    assert res.params["eta"].all() and torch.equal(res.params["tau"], torch.ones_like(res.params["tau"]))
    res = train(compose_cfg(*PENDULUM, "iterations=0", "policy.kind=mlp"), run_dir=str(tmp_path / "mlp"))
    assert torch.equal(res.params["tau"], torch.full_like(res.params["tau"], 0.3))
    res = train(compose_cfg(*PENDULUM, "iterations=0", "env.tau0_action_fraction=null"), run_dir=str(tmp_path / "off"))
    assert torch.equal(res.params["tau"], torch.full_like(res.params["tau"], 0.3))


def test_a_restart_widens_tau_back_to_the_runs_own_start(tmp_path):
    """IW-PGPE-OB+'s restarts take the run's τ₀ per coordinate, not env.default_tau0's scalar."""
    from pgpe_rl.train import _Run

    run = _Run(compose_cfg(*PENDULUM, "algo=iw_pgpe_ob_plus", "iterations=1"), str(tmp_path))
    try:
        start = run.params.tau.detach()
        assert torch.equal(torch.as_tensor(run.option("restart").tau0).expand_as(start), start)
        assert float(start.max()) != 0.3
    finally:
        run.close()


def test_the_start_scales_each_actions_column_by_its_own_range():
    """τ₀ = c·h_j/√ℓ for the coordinates feeding action j (Θ row-major [ℓ, k]), at least the floor;
    an action without two finite bounds keeps the fallback τ₀ (the config's default_tau0)."""
    from pgpe_rl.trainers.episode_task import action_scaled_tau0

    low = torch.tensor([-2.0, 0.0, -math.inf, -0.01])
    high = torch.tensor([2.0, 1.0, 1.0, 0.01])
    tau = action_scaled_tau0(0.5, low, high, 4, fallback=0.3, floor=0.05)
    assert tau.dtype == torch.float64 and tau.shape == (4 * 4,)
    assert tau.reshape(4, 4).tolist() == [[0.5, 0.125, 0.3, 0.05]] * 4  # 0.5·2/2, 0.5·0.5/2, fallback, floor
    with pytest.raises(ValueError, match="needs the action's bounds"):
        action_scaled_tau0(0.5, None, None, 4, fallback=0.3, floor=0.05)


@pytest.mark.parametrize("gym_id, d", [("Hopper-v5", 12 * 3), ("HalfCheetah-v5", 18 * 6), ("MountainCarContinuous-v0", 3),
                                        ("Swimmer-v5", 9 * 2), ("Pendulum-v1", 4)])
def test_each_suite_task_and_one_outside_it_trains_from_the_cli_config(tmp_path, gym_id, d):
    """``env=gym env.id=<id>`` as written, normalised, without a wrapper: the suite's MuJoCo tasks,
    mountain car, and Swimmer-v5 / Pendulum-v1 outside the suite; θ of d = (o + 1)·k."""
    args = ("env=gym", f"env.id={gym_id}", "env.horizon=30", "env.normalize_obs=true", "trials=1", "episodes=2",
            "eval_episodes=1", "iterations=2", "logger.progress=false", "logger.plot=false", "logger.tensorboard=false")
    res = train(compose_cfg(*args), run_dir=str(tmp_path))
    assert res.params["eta"].shape == (1, d)
    assert bool((res.params["eta"] != 0).any())  # it left env=gym's η₀ = 0: the run stepped
    assert torch.isfinite(res.expected_return).all() and res.expected_return.shape == (3, 1)
    lengths = [v for tag, _, v in latest_checkpoint(str(tmp_path))["history"] if tag == "train/episode_length"]
    assert len(lengths) == 2 and all(1 <= v <= 30 for v in lengths)


def test_a_resumed_gym_run_with_a_normaliser_is_bit_identical(tmp_path):
    """Counter-based seeds per collection and the normaliser's statistics in the checkpoint."""
    args = (*PENDULUM, "iterations=4", "checkpoint_every=2", "env.normalize_obs=true", "algo=iw_pgpe_ob_plus")
    ref = train(compose_cfg(*args), run_dir=str(tmp_path / "ref"))
    cut = tmp_path / "cut"
    train(compose_cfg(*args), run_dir=str(cut))
    os.remove(cut / "checkpoints" / "ckpt_00000004.pt")  # as if killed after iteration 2's checkpoint
    res = train(compose_cfg(*args, f"resume={cut}"))
    for k in ref.params:
        assert torch.equal(ref.params[k], res.params[k]), k
    assert torch.equal(ref.expected_return, res.expected_return)
    a, b = latest_checkpoint(str(tmp_path / "ref")), latest_checkpoint(str(cut))
    assert a["history"] == b["history"]
    norm_a, norm_b = a["episode_task"]["normalizer"], b["episode_task"]["normalizer"]
    assert set(norm_a) == {"count", "mean", "m2", "loc", "scale"}
    assert all(torch.equal(norm_a[k], norm_b[k]) for k in norm_a)
    assert float(norm_a["count"].min()) > 0  # it saw the states


def test_actions_are_clipped_to_the_bounds_of_the_action_space(tmp_path):
    """MountainCarContinuous charges 0.1·a² per step: θ of scale 100 gives |a| ≫ 1; clipped to
    [−1, 1] the cost of a 999-step episode is at most 99.9 (a return ≥ −99.9, plus 100 at the goal)."""
    args = ("env=gym", "env.id=MountainCarContinuous-v0", "env.horizon=999", "trials=1", "episodes=2", "eval_episodes=1",
            "iterations=1", "algo.explore.eta0_std=100", "logger=none")
    res = train(compose_cfg(*args), run_dir=str(tmp_path / "clip"))
    assert float(res.expected_return.min()) >= -99.9 - 1e-9
    res = train(compose_cfg(*args, "env.clip_actions=false"), run_dir=str(tmp_path / "raw"))
    assert float(res.expected_return.min()) < -1000.0  # what a user saw before (−163984 in one evaluation)


@pytest.mark.parametrize(
    ("overrides", "key", "why"),
    [
        (("env.id=NoSuchTask-v0",), "env.id='NoSuchTask-v0'", "is not a Gymnasium id"),
        (("env.id=CartPole-v1",), "env.id='CartPole-v1'", "Discrete"),
        (("algo=rwr", "env.normalize_obs=true", "env.features=identity"), "env.features='identity'", "needs the bias feature"),
        (("collector.workers=3",), "collector.workers=3", "must divide trials·episodes = 100"),
        (("trials=2", "episodes=4", "eval_episodes=3", "collector.workers=4"), "collector.workers=4",
         "must divide trials·c (evaluation round) = 6"),
        (("collector.workers=2", "collector.shards=4"), "collector.shards=4", "leave it null"),
        (("env.features=mountain_car_kernels",), "env.features='mountain_car_kernels'", "auto | identity | identity_bias"),
        (("env.max_episode_steps=0",), "env.max_episode_steps=0", "≥ 1"),
        (("env.normalizer_clear_shift=0",), "env.normalizer_clear_shift=0.0", "> 0"),
        (("+env.kwargs.nonsense=3",), "env.kwargs={'nonsense': 3}", "gymnasium.make('InvertedPendulum-v5', **env.kwargs) refused"),
        # before session 44 it passed the check and the run died of SIGABRT headless (a window per slot otherwise)
        (("env.id=Hopper-v5", "+env.kwargs.render_mode=human"), "env.kwargs.render_mode='human'", "do not render on screen"),
    ],
)
def test_a_bad_gym_config_names_its_key_before_anything_is_built(tmp_path, overrides, key, why):
    cfg = compose_cfg("env=gym", *overrides, f"out_dir={tmp_path / 'run'}")
    with pytest.raises(ConfigError) as err:
        check_config(cfg)
    assert str(err.value).startswith(key) and why in str(err.value), str(err.value)
    assert not (tmp_path / "run").exists()


def test_the_generic_gym_config_validates():
    validate(compose_cfg("env=gym"))
    validate(compose_cfg("env=gym", "env.id=HalfCheetah-v5", "env.normalize_obs=true", "policy.kind=mlp"))


def test_a_saved_config_with_the_old_key_gym_id_is_read_as_env_id():
    from pgpe_rl.config import from_yaml, to_yaml

    text = to_yaml(compose_cfg("env=gym_pendulum")).replace("  id: Pendulum-v1", "  gym_id: Pendulum-v1")
    assert "gym_id: Pendulum-v1" in text
    assert from_yaml(text).env.id == "Pendulum-v1"


def test_the_evaluation_runs_in_rounds_no_larger_than_the_training_batch():
    """At trials=10 episodes=10 eval_episodes=100 the evaluation env had 2000 MuJoCo slots (2 GB)."""
    from pgpe_rl.trainers.episode_task import eval_round

    assert eval_round(200, 10) == 10 and eval_round(4, 6) == 4 and eval_round(14, 6) == 2 and eval_round(6, 1) == 1
    from pgpe_rl.train import _Run

    run = _Run(compose_cfg(*PENDULUM, "episodes=4", "eval_episodes=5", "iterations=1"), run_dir="unused")
    try:
        assert tuple(run.eval_env.batch_size) == (2 * 2,)  # c = 2 divides 2E = 10, c ≤ N = 4
        g = torch.Generator().manual_seed(0)
        theta = run.params.sample(10, g)
        r = run.episode_task.evaluate(theta, 0)
        assert r.shape == (2, 10) and bool((r >= 1).all())
        again = run.episode_task.evaluate(theta, 0)
        assert torch.equal(r, again)  # each round seeded from (seed, round, iteration)
    finally:
        run.close()


def _same_run(a, b):
    for k in a.params:
        assert torch.equal(a.params[k], b.params[k]), k
    assert torch.equal(a.expected_return, b.expected_return)
    assert torch.equal(a.mean_policy_return, b.mean_policy_return)


WORKER_RUN = (*PENDULUM, "iterations=3", "env.normalize_obs=true", "algo=iw_pgpe_ob_plus")


@pytest.mark.parametrize("algo", ["iw_reinforce_ob"])
def test_k_worker_processes_from_the_cli_give_the_one_process_bits(tmp_path, monkeypatch, algo):
    """collector.workers=2: TorchRL's MultiSyncCollector, 2 processes of 6 training slots (and of
    4 evaluation slots) each, every worker seeded alike per collection and its slots offset by its
    share: the same episodes, the same normaliser, the same ρ as in one process. For the REINFORCE
    family the action noise table travels with the weights and is read by each slot's step.

    Only the REINFORCE family runs here (session 42: the suite's time): PGPE's θ per episode on K
    workers is checked through ``train`` by ``test_your_own_torchrl_env_on_k_worker_processes_…``
    and at the collector by ``tests/collectors/test_torchrl_collect.py``; the normaliser and the
    action noise table only by this run."""
    from torchrl.collectors import MultiSyncCollector

    import pgpe_rl.train
    from tests.collectors._workers import descendants

    run = (*WORKER_RUN, f"algo={algo}")
    one = train(compose_cfg(*run), run_dir=str(tmp_path / "one"))
    seen, before = [], descendants()

    class Looked(pgpe_rl.train._Run):  # the run's own collectors, as train() built them
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            seen.append((self.episode_task.train._collector, self.episode_task.train.workers,
                         tuple(self.train_env.batch_size), len(descendants() - before)))

    monkeypatch.setattr(pgpe_rl.train, "_Run", Looked)
    two = train(compose_cfg(*run, "collector.workers=2"), run_dir=str(tmp_path / "two"))
    [(collector, workers, batch_size, processes)] = seen
    assert isinstance(collector, MultiSyncCollector)
    assert workers == 2 and batch_size == (1,)  # specs only in this process
    assert processes >= 4  # 2 training + 2 evaluation workers
    _same_run(one, two)
    a, b = latest_checkpoint(str(tmp_path / "one")), latest_checkpoint(str(tmp_path / "two"))
    assert a["history"] == b["history"]
    assert all(torch.equal(a["episode_task"]["normalizer"][k], b["episode_task"]["normalizer"][k])
               for k in a["episode_task"]["normalizer"])


@pytest.mark.parametrize("algo", ["reinforce_ob"])
def test_ray_actors_from_the_cli_give_the_one_process_bits(tmp_path, local_ray, algo):
    """collector=ray collector.workers=2: TorchRL's RayCollector (2 training actors of 1 CPU and 2
    evaluation actors of none, on the running Ray of 2 CPUs), the one-process bits: the normaliser,
    the weights and the REINFORCE family's action noise sent to the actors. PGPE's θ per episode
    on Ray actors is checked at the collector (``tests/collectors/test_torchrl_collect.py``); its
    run here (``iw_pgpe_ob_plus``, 30 s) was dropped in session 42 for the suite's time."""
    run = (*WORKER_RUN, f"algo={algo}")
    one = train(compose_cfg(*run), run_dir=str(tmp_path / "one"))
    ray_run = train(compose_cfg(*run, "collector=ray", "collector.workers=2"), run_dir=str(tmp_path / "ray"))
    _same_run(one, ray_run)


# ---------------------------------------------------------------------------- env=torchrl
OWN = ("env=torchrl", "env.make=tests.envs._factories:countdown", "env.horizon=10", "trials=2", "episodes=5",
       "eval_episodes=2", "logger=none")


def test_your_own_torchrl_env_trains_from_the_cli_config(tmp_path):
    """``env=torchrl env.make=module:function``: the countdown env's slot e ends after 3 + e mod 5
    steps and pays the action received (clipped to [−10, 10]) per step; a = clip(Θᵀ[s; 1])."""
    from tests.collectors._gym_workers import countdown_length

    res = train(compose_cfg(*OWN, "iterations=6", "store.keep_trajectories=true"), run_dir=str(tmp_path))
    assert res.params["eta"].shape == (2, (2 + 1) * 1)
    ckpt = latest_checkpoint(str(tmp_path))
    lengths = [v for tag, _, v in ckpt["history"] if tag == "train/episode_length"]
    # every episode ended early, at its own step: the mean length over the 10 slots
    assert lengths == pytest.approx([sum(countdown_length(e) for e in range(10)) / 10] * 6)
    store = ckpt["store"]["data"]
    assert torch.equal(store["trajectory"]["mask"].sum(-1), store["length"])
    # the returns can only be as large as the clip allows, and the search climbs towards it: the
    # mean policy's return (deterministic here) rises at every iteration from 0 (η₀ = 0, a = 0).
    # The sampled returns compared before (session 41's audit) stayed green with the ascent
    # turned into descent, or with no step at all: they are mostly sampling noise
    assert float(res.expected_return.abs().max()) <= 10.0 * 7 + 1e-9
    mean_policy = res.mean_policy_return  # [iterations + 1, trials]
    assert bool((mean_policy[0] == 0).all()) and bool((mean_policy[1:] > mean_policy[:-1]).all()), mean_policy
    assert bool((mean_policy[-1] > 5.0).all()), mean_policy


def test_a_serial_env_factory_trains_from_the_cli_config(tmp_path):
    """``SerialEnv(n, lambda: GymEnv("Pendulum-v1"))``: its episodes start apart; before, asking the env whether it is
    deterministic sent torchrl's SerialEnv, not yet started, into endless recursion, and closing it
    unstarted (the config check, ``load_policy``) raised "trying to close a closed environment"."""
    res = train(compose_cfg("env=torchrl", "env.make=tests.envs._factories:serial", "env.horizon=20", "trials=1",
                            "episodes=4", "eval_episodes=2", "iterations=2", "logger=none", "store.keep_trajectories=true"),
                run_dir=str(tmp_path))
    assert res.mean_policy_return.shape == (3, 1) and bool(torch.isfinite(res.mean_policy_return).all())
    lengths = [v for tag, _, v in latest_checkpoint(str(tmp_path))["history"] if tag == "train/episode_length"]
    assert lengths == [20.0, 20.0]  # Pendulum-v1 never ends early: every slot runs the horizon
    # each episode starts from its own state (before session 41 all 4 of an iteration shared one)
    starts = latest_checkpoint(str(tmp_path))["store"]["data"]["trajectory"]["observation"][..., 0, :].reshape(-1, 3)
    assert len({tuple(row.tolist()) for row in starts}) == starts.shape[0] == 8
    # pgpe-eval's load_policy builds the env for its specs and closes it (before: the same close error)
    from pgpe_rl.learned import load_policy

    returns = load_policy(str(tmp_path)).evaluate(episodes=2)
    assert returns.shape == (2,) and bool(torch.isfinite(returns).all())


@pytest.mark.parametrize("algo", ["iw_pgpe_ob", "iw_reinforce_ob"])
def test_a_one_step_horizon_trains(tmp_path, algo):
    """T = 1 (a one-step task, a contextual bandit): every record is one step long, and its return
    is the one reward the countdown env paid, the action applied (clipped to [−10, 10])."""
    args = (*[a for a in OWN if not a.startswith("env.horizon=")], "env.horizon=1", f"algo={algo}", "iterations=3")
    res = train(compose_cfg(*args), run_dir=str(tmp_path))
    assert bool(torch.isfinite(res.expected_return).all())
    mean = res.params["eta" if algo == "iw_pgpe_ob" else "mu"]  # η (Θ's mean) or M: both start at 0 here
    assert bool((mean.reshape(2, -1) != 0).any(-1).all())  # every trial stepped
    store = latest_checkpoint(str(tmp_path))["store"]["data"]
    assert bool((store["length"] == 1).all())
    if algo == "iw_pgpe_ob":  # a = clip(Θᵀ[t, e, 1]) at t = 0, slot e = 5·trial + episode
        theta = store["theta"]  # [3 iterations × N = 5 records, 2 trials, d = 3], chronological
        slot = 5.0 * torch.arange(2, dtype=theta.dtype) + (torch.arange(15) % 5).to(theta.dtype).unsqueeze(-1)
        want = (theta[..., 1] * slot + theta[..., 2]).clamp(-10.0, 10.0)
        torch.testing.assert_close(store["return"], want, rtol=1e-6, atol=1e-5)  # the env's float32


@pytest.mark.parametrize("algo", ["iw_pgpe_ob", "iw_pgpe_ob_plus", "iw_reinforce_ob"])
def test_nan_from_a_torchrl_env_names_its_place_and_loses_nothing(tmp_path, monkeypatch, algo):
    """RELIABILITY's first fault on the path of any TorchRL env: slot 3 pays NaN at step 2 of
    iteration 1's collection. The error names the iteration, the episode, the step and the last
    action, and the run's last checkpoint (ρ, optimizer, store, normaliser, RNG, history) is the
    one a clean run of the same env writes after iteration 0: the poisoned records entered nothing."""
    import functools

    from pgpe_rl.checkpoint import save_checkpoint
    from pgpe_rl.collectors import NonFiniteRolloutError

    args = (*[a for a in OWN if not a.startswith("env.make=")], f"algo={algo}", "iterations=3", "checkpoint_every=1",
            "env.normalize_obs=true", "env.normalizer_clear_shift=100")  # a moving map keeps the records here
    with pytest.raises(NonFiniteRolloutError, match=r"nan in \('next', 'reward'\) of episode 3 \(index \[0, 3\] of "
                       r"\[\*B, N\] = \[2, 5\]\) at step 2 of 10, iteration 1; last action \[-?\d"):
        train(compose_cfg(*args, "env.make=tests.envs._factories:poisoned_countdown"), run_dir=str(tmp_path / "bad"))
    # the clean run keeps every checkpoint, so that iteration 1's is there to compare with
    monkeypatch.setattr("pgpe_rl.train.save_checkpoint", functools.partial(save_checkpoint, keep=10))
    train(compose_cfg(*args, "env.make=tests.envs._factories:countdown"), run_dir=str(tmp_path / "clean"))
    bad = latest_checkpoint(str(tmp_path / "bad"))
    clean = torch.load(tmp_path / "clean" / "checkpoints" / "ckpt_00000001.pt", weights_only=True)
    assert bad["iteration"] == clean["iteration"] == 1
    assert bad["store"]["groups"] and bad["episode_task"]["normalizer"]  # iteration 0's records and map are there
    for key in set(clean) - {"config_yaml", "checksum"}:
        assert same_state(bad[key], clean[key]), key


def test_your_own_torchrl_env_on_k_worker_processes_gives_the_one_process_bits(tmp_path):
    one = train(compose_cfg(*OWN, "iterations=2"), run_dir=str(tmp_path / "one"))
    two = train(compose_cfg(*OWN, "iterations=2", "collector.workers=2"), run_dir=str(tmp_path / "two"))
    _same_run(one, two)


def test_env_kwargs_reach_gymnasium_make_and_the_factory(tmp_path):
    """+env.kwargs.<k>=<v>: Hopper-v5 with terminate_when_unhealthy=false never ends early (θ of
    scale 10 topples it at once otherwise); the Point env from start = 1 ends after one step."""
    hop = ("env=gym", "env.id=Hopper-v5", "env.horizon=30", "trials=1", "episodes=2", "eval_episodes=1", "iterations=1",
           "algo.explore.eta0_std=10", "logger=none")
    lengths = {}
    for name, extra in (("ends", ()), ("stands", ("+env.kwargs.terminate_when_unhealthy=false",))):
        train(compose_cfg(*hop, *extra), run_dir=str(tmp_path / name))
        lengths[name] = [v for tag, _, v in latest_checkpoint(str(tmp_path / name))["history"] if tag == "train/episode_length"]
    assert lengths["stands"] == [30.0] and lengths["ends"][0] < 30
    # the Point env's mean policy θ = η₀ = 0 never moves: 20 steps of −|s|, a return of −20·start
    point = ("env=torchrl", "env.make=pgpe_rl.envs.examples:point", "env.horizon=20", "trials=1", "episodes=2",
             "eval_episodes=2", "iterations=0", "logger=none")
    for start, extra in ((3.0, ()), (1.5, ("+env.kwargs.start=1.5",))):
        res = train(compose_cfg(*point, *extra), run_dir=str(tmp_path / f"point{start}"))
        assert res.mean_policy_return.tolist() == [[-20 * start]]
    with pytest.raises(ConfigError, match=r"env\.kwargs=\{'a': 1\}: env\.name=toy: only env=gym and env=torchrl"):
        check_config(compose_cfg("env=toy", "+env.kwargs.a=1"))


@pytest.mark.parametrize(
    ("overrides", "key", "why"),
    [
        (("env.make=null",), "env.make=None", "env.name=torchrl needs an env factory"),
        (("env.make=no_such_module_xyz:make",), "env.make='no_such_module_xyz:make'", "cannot import"),
        (("env.make=tests.envs._factories:not_an_env",), "env.make=", "not a TorchRL EnvBase"),
        (("env.make=tests.envs._factories:discrete",), "env.make=", "need a floating action"),
        (("env.make=tests.envs._factories:countdown_without_index", "collector.workers=2"), "env.make=",
         "takes no first_index"),
        (("env.make=tests.envs._factories:countdown", "+env.kwargs.size=3"), "env.make=",
         "does not take the keywords {'size': 3} (env.kwargs)"),
        (("env.features=cartpole_kernels",), "env.features='cartpole_kernels'", "auto | identity | identity_bias"),
        (("env.max_episode_steps=5",), "env.max_episode_steps=5", "Gymnasium's time limit"),
    ],
)
def test_a_bad_torchrl_env_config_names_its_key_before_anything_is_built(tmp_path, overrides, key, why):
    cfg = compose_cfg(*OWN, *overrides, f"out_dir={tmp_path / 'run'}")
    with pytest.raises(ConfigError) as err:
        check_config(cfg)
    assert str(err.value).startswith(key) and why in str(err.value), str(err.value)
    assert not (tmp_path / "run").exists()


def test_an_unbounded_action_starts_from_the_default_tau_and_trains(tmp_path):
    """TorchRL's ``Unbounded`` action spec reports its space as ±finfo.max; taken as bounds they gave
    τ₀ = 0.5·h/√ℓ ≈ 10³⁸ and the first collection stopped on a −inf reward (before session 41).
    No bound, so env.default_tau0 (0.3) for every coordinate, and the run trains."""
    args = (*[a for a in OWN if not a.startswith("env.make=")], "env.make=tests.envs._factories:unbounded_action")
    start = train(compose_cfg(*args, "iterations=0"), run_dir=str(tmp_path / "start"))
    assert torch.equal(start.params["tau"], torch.full((2, 3), 0.3, dtype=start.params["tau"].dtype))
    res = train(compose_cfg(*args, "iterations=2"), run_dir=str(tmp_path / "run"))
    assert bool(torch.isfinite(res.expected_return).all()) and bool(torch.isfinite(res.params["tau"]).all())
    assert bool((res.params["eta"] != 0).any(-1).all())  # every trial stepped from η₀ = 0


def test_a_bound_at_the_dtypes_largest_value_is_no_bound():
    """Box(−finfo.max, finfo.max), Gymnasium's idiom for an unbounded action, next to a bounded one:
    (−10, 10) and (−inf, inf), so the start rule scales the first and keeps the default for the other."""
    from pgpe_rl.collectors.torchrl_collect import action_bounds
    from tests.envs._factories import huge_box_action, unbounded_action

    low, high = action_bounds(huge_box_action(1))
    assert low.tolist() == [-10.0, -math.inf] and high.tolist() == [10.0, math.inf]
    assert action_bounds(unbounded_action(1)) == (None, None)


def test_a_scalar_action_is_refused_and_the_fix_the_error_names_trains(tmp_path):
    """An action spec ``[E]`` (a scalar per slot, no action dim): before session 41 the check on one
    slot read k = 1, and the run on E = 10 slots read k = 10, trained θ of d = 30, fed the env
    actions [10, 10], and exited 0. The config check now refuses it naming the transform that
    fixes it, and the env with that transform trains with k = 1."""
    args = [a for a in OWN if not a.startswith("env.make=")]
    with pytest.raises(ConfigError, match=r"env\.make=.*scalar per slot.*UnsqueezeTransform"):
        check_config(compose_cfg(*args, "env.make=tests.envs._factories:scalar_action"))
    res = train(compose_cfg(*args, "env.make=tests.envs._factories:scalar_action_unsqueezed", "iterations=2"),
                run_dir=str(tmp_path))
    assert res.params["eta"].shape == (2, 3) and bool(torch.isfinite(res.expected_return).all())
    assert bool((res.params["eta"] != 0).any(-1).all())  # every trial stepped from η₀ = 0


@pytest.mark.parametrize("env", ["gym", "torchrl"])
def test_the_episode_envs_store_no_trajectories_by_default_and_the_same_rho(tmp_path, env):
    """configs/env/gym.yaml and torchrl.yaml set store.keep_trajectories=false: padded to the horizon,
    the trajectories made the store and every checkpoint grow with the history (Hopper-v5 at the
    defaults: +11 MB per iteration, 55 MB after 5; Humanoid-v5 +300 MB, an outside probe), and no
    loss reads them. ρ is the same bit for bit with them kept; the thesis' tasks keep them."""
    args = (*PENDULUM, "iterations=3") if env == "gym" else (*OWN, "iterations=3")
    lean = train(compose_cfg(*args), run_dir=str(tmp_path / "lean"))
    assert "trajectory" not in latest_checkpoint(str(tmp_path / "lean"))["store"]["data"]
    full = train(compose_cfg(*args, "store.keep_trajectories=true"), run_dir=str(tmp_path / "full"))
    assert "trajectory" in latest_checkpoint(str(tmp_path / "full"))["store"]["data"]
    for k in full.params:
        assert torch.equal(lean.params[k], full.params[k]), k
    assert compose_cfg("env=mountain_car").store.keep_trajectories is True


def test_a_dead_torchrl_collector_worker_is_reported_as_worker_died_naming_the_iteration():
    """env=gym/env=torchrl with collector.workers=K collect through TorchRL's multi-process
    collector, which does not rerun a collection whose worker died: before session 44 the run
    stopped with TorchRL's "At least one process failed" only (an outside probe killed one with
    SIGKILL). It is now a WorkerDiedError naming the iteration, what it was doing, and that the
    last checkpoint resumes the run; another RuntimeError passes through unchanged."""
    from pgpe_rl.collectors import WorkerDiedError
    from pgpe_rl.trainers.episode_task import EpisodeTaskCollection

    task = EpisodeTaskCollection.__new__(EpisodeTaskCollection)  # _guard reads nothing of the instance

    def dead():
        raise RuntimeError("At least one process failed: worker 1 (exit code -9). Check for more infos in the log.")

    with pytest.raises(WorkerDiedError, match=r"a worker of the evaluation of iteration 4 died \(At least one process failed: "
                                              r"worker 1 \(exit code -9\).*pgpe-train resume=<run dir> goes on from it"):
        task._guard(4, "evaluation", dead)

    def other():
        raise RuntimeError("shape mismatch")

    with pytest.raises(RuntimeError, match="^shape mismatch$"):
        task._guard(4, "collection", other)
    assert task._guard(4, "collection", lambda: 7) == 7
