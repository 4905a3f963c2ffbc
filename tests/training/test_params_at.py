"""train(..., params_at=...): the parameters at chosen iterations, as a run stopped there ends."""

from __future__ import annotations

import torch

from pgpe_rl.train import train

from ._util import compose_cfg


def _cfg(iterations, algo="iw_pgpe_ob"):
    return compose_cfg("env=toy", f"algo={algo}", "trials=2", "episodes=4", f"iterations={iterations}",
                       "eval_episodes=4", "logger=none")


def test_kept_parameters_are_those_of_runs_stopped_there(tmp_path):
    full = train(_cfg(5), str(tmp_path / "full"), params_at=[0, 2, 5, 9])
    assert sorted(full.params_at) == [0, 2, 5]  # 9 is never reached
    for it in (0, 2):
        short = train(_cfg(it), str(tmp_path / f"s{it}"))
        for k, v in short.params.items():
            assert torch.equal(full.params_at[it][k], v), (it, k)
    for k, v in full.params.items():
        assert torch.equal(full.params_at[5][k], v)
    # keeping them changes nothing else
    plain = train(_cfg(5), str(tmp_path / "plain"))
    assert torch.equal(plain.expected_return, full.expected_return)
    assert all(torch.equal(plain.params[k], full.params[k]) for k in plain.params)
    assert plain.params_at == {}


def test_kept_parameters_are_copies(tmp_path):
    res = train(_cfg(2, "reinforce_ob"), str(tmp_path), params_at=[1])
    assert set(res.params_at[1]) == set(res.params)
    assert not torch.equal(res.params_at[1]["mu"], res.params["mu"])  # a copy, not the live tensor
