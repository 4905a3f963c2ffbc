"""benchmarks/gym_suite.py's own pieces: ARS V2-t (Mania et al. 2018, Algorithm 2) and its state
normaliser, on problems whose answer is known. No timing, no env episodes of the suite itself."""

from __future__ import annotations

import numpy as np
import pytest

from ._benchmarks import load_benchmark


@pytest.fixture(scope="module")
def suite():
    return load_benchmark("gym_suite", "gym_suite_test")


def test_the_normaliser_equals_numpy_on_the_states_it_was_given(suite):
    rng = np.random.default_rng(0)
    # the third coordinate barely moves (variance ~1e-12 ≤ 1e-8): σ = 1 there
    batches = [rng.normal(loc=[3.0, -1.0, 5.0], scale=[0.5, 4.0, 1e-6], size=(n, 3)) for n in (1, 7, 50, 3)]
    norm = suite.RunningNormalizer(3)
    for b in batches:
        norm.update(b)
    every = np.concatenate(batches)
    assert norm.count == len(every)
    np.testing.assert_allclose(norm.mean, every.mean(0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(norm.var, every.var(0), rtol=1e-10, atol=1e-15)
    # the map is frozen until refresh
    assert np.array_equal(norm.loc, np.zeros(3)) and np.array_equal(norm.scale, np.ones(3))
    norm.refresh()
    np.testing.assert_allclose(norm.loc, every.mean(0), rtol=1e-12)
    var = every.var(0)
    expect = np.where(var > 1e-8, every.std(0), 1.0)
    np.testing.assert_allclose(norm.scale, expect, rtol=1e-10)
    assert var[2] <= 1e-8 and norm.scale[2] == 1.0
    np.testing.assert_allclose(norm.apply(every), (every - every.mean(0)) / expect, rtol=1e-9, atol=1e-12)


def test_the_ars_step_is_the_papers_update_on_a_hand_worked_case(suite):
    """N = 3 directions, b = 2: the top two by max(r₊, r₋) are k = 2 (max 5) and k = 1 (max 4.5;
    by r₊ alone it would be k = 0); σ_R = the population std of the four returns used;
    M + α/(bσ_R)·Σ (r₊ − r₋) δ_k."""
    M = np.array([[1.0], [2.0]])
    delta = np.array([[[1.0], [0.0]], [[0.0], [1.0]], [[2.0], [-1.0]]])
    rp, rm = np.array([4.0, 0.0, 2.0]), np.array([1.0, 4.5, 5.0])
    used = np.array([2.0, 0.0, 5.0, 4.5])
    expect = M + 0.1 / (2 * used.std()) * ((2.0 - 5.0) * delta[2] + (0.0 - 4.5) * delta[1])
    np.testing.assert_allclose(suite.ars_step(M, delta, rp, rm, alpha=0.1, top=2), expect, rtol=1e-14)
    # all returns used equal: σ_R = 0, no step (nothing is divided by it)
    same = suite.ars_step(M, delta, np.ones(3), np.ones(3), alpha=0.1, top=2)
    assert np.array_equal(same, M)


def test_ars_v2t_climbs_a_one_dimensional_quadratic(suite):
    """f(θ) = −(θ − 3)²: from M₀ = 0, ARS V2-t ends within 0.1 of the maximiser 3, and f rises."""
    calls = []

    def objective(thetas, it):
        calls.append(it)
        return -((thetas.reshape(-1) - 3.0) ** 2)

    seen = []
    M = suite.ars_v2t(objective, np.zeros((1, 1)), iterations=300, n_dirs=4, top=2, alpha=0.05, nu=0.1,
                      rng=np.random.default_rng(1), after_step=lambda m, j: seen.append(float(m[0, 0])))
    assert abs(float(M[0, 0]) - 3.0) < 0.1
    assert calls == list(range(300)) and len(seen) == 300
    assert -((seen[-1] - 3.0) ** 2) > -((seen[10] - 3.0) ** 2)


def test_ars_refuses_a_top_count_outside_its_directions(suite):
    with pytest.raises(ValueError, match="top=5"):
        suite.ars_v2t(lambda t, i: np.zeros(len(t)), np.zeros((1, 1)), 1, n_dirs=4, top=5, alpha=0.1, nu=0.1,
                      rng=np.random.default_rng(0))


def test_episodes_to_threshold_and_the_censored_median(suite):
    assert suite.first_reach([0, 10, 20, 30], [1.0, 5.0, 9.0, 12.0], 9.0) == 20
    assert suite.first_reach([0, 10], [1.0, 5.0], 9.0) is None
    task = suite.TASKS["InvertedPendulum-v5"]
    res = [{"spec": {"seed": s}, "episodes_to_threshold": e, "final_return": f, "env_steps": 1, "wall_s": 1.0}
           for s, e, f in [(0, 100, 1.0), (1, 200, 2.0), (2, None, 3.0), (3, None, 4.0), (4, None, 5.0)]]
    sm = suite.summarise(res, task)
    assert sm["success"] == pytest.approx(0.4)
    assert sm["median"] == float("inf") and sm["q25"] == 200.0  # 3 of 5 never reached it: the median is > budget
    assert sm["final_mean"] == pytest.approx(3.0) and sm["final_se"] == pytest.approx(np.std([1, 2, 3, 4, 5], ddof=1) / np.sqrt(5))


def test_report_of_a_directory_without_units_names_it(suite, tmp_path, monkeypatch):
    """--report on a directory with no unit files of the asked tasks: an error naming the flag and
    the folder, not a matplotlib traceback from a figure of zero tasks."""
    monkeypatch.setattr("sys.argv", ["gym_suite.py", "--tasks", "InvertedPendulum-v5", "--report", str(tmp_path)])
    with pytest.raises(SystemExit, match=r"--report .*no unit files of --tasks InvertedPendulum-v5 in .*units"):
        suite.main()


def test_report_keeps_the_lr_chosen_on_the_tuning_seeds(suite, tmp_path, monkeypatch):
    """--report re-chooses evotorch's lr on the tuning seeds, as the run did, and says so; the
    reported seeds' units of another lr (an earlier grid's choice) do not enter the table, even
    where they would look better."""
    import json

    task = suite.TASKS["InvertedPendulum-v5"]
    spec_task = {**suite.asdict(task), "threshold": 10.0, "budget": 300}
    units = tmp_path / "units"
    units.mkdir()

    def unit(method, seed, reach, lr=None):
        spec = {"task": spec_task, "method": method, "seed": seed, "eval_episodes": 3, **({"lr": lr} if lr else {})}
        r = suite.unit_result(spec, [0, reach, 300], [0.0, 20.0, 20.0], 10, 1.0)  # reaches 10 at `reach`
        (units / f"{spec_task['id']}__{suite.method_name(method, lr)}__s{seed}.json").write_text(json.dumps(r))

    for s in (0, 1):
        unit("evotorch", s, 100, lr=0.05)  # better on the tuning seeds
        unit("evotorch", s, 200, lr=0.01)
    for s in (100, 101):
        unit("evotorch", s, 200, lr=0.05)
        unit("evotorch", s, 100, lr=0.01)  # better on the reported seeds: must not be picked
        unit("iw_pgpe_ob_plus", s, 100)
        unit("iw_pgpe_ob_plus_mis", s, 50)  # a measured variant (suite.MEASURED), better: never "ours best"
        unit("tiw_enac", s, 20)  # another pgpe_rl method, better still: neither "ours best" nor a peer
    monkeypatch.setattr("sys.argv", ["gym_suite.py", "--tasks", "InvertedPendulum-v5", "--seeds", "100-101",
                                     "--tune-seeds", "0-1", "--report", str(tmp_path)])
    suite.main()
    text = (tmp_path / "gym_suite.md").read_text()
    assert "evotorch_lr0.05" in text and "evotorch_lr0.01 " not in text and "| evotorch_lr0.01 |" not in text
    assert "chosen on the tuning seeds [0, 1]: InvertedPendulum-v5: 0.05" in text
    assert "| InvertedPendulum-v5 | iw_pgpe_ob_plus | evotorch_lr0.05 | 0.50 |" in text
    assert "| InvertedPendulum-v5 | 10 | 10 | 300 | iw_pgpe_ob_plus_mis | 50 |" in text  # measured, listed
    assert "| tiw_enac | 20 |" in text
