"""torch's global RNG during a run: seeded from the run's seed, and the caller's left as it was."""

from __future__ import annotations

import torch

from pgpe_rl.checkpoint import latest_checkpoint
from pgpe_rl.train import train

from ._util import compose_cfg


def _run(tmp_path, name, seed=0, consumed=0):
    cfg = compose_cfg("env=toy", "algo=pgpe_ob", "trials=2", "episodes=3", "iterations=2", "logger=none",
                      f"seed={seed}")
    torch.manual_seed(7)
    torch.rand(consumed)  # the caller's global RNG in another state
    before = torch.get_rng_state()
    train(cfg, run_dir=str(tmp_path / name))
    assert torch.equal(torch.get_rng_state(), before), "train() moved the caller's global RNG"
    return latest_checkpoint(str(tmp_path / name))


def test_the_checkpointed_global_rng_follows_the_seed_not_the_callers_state(tmp_path):
    first, other_caller, other_seed = (_run(tmp_path, "a"), _run(tmp_path, "b", consumed=1000),
                                       _run(tmp_path, "c", seed=1))
    assert torch.equal(first["rng"]["torch"], other_caller["rng"]["torch"])
    assert torch.equal(first["loss"]["hyper_policy.eta"], other_caller["loss"]["hyper_policy.eta"])
    assert not torch.equal(first["rng"]["torch"], other_seed["rng"]["torch"])


def test_a_draw_from_the_global_rng_inside_a_run_is_the_same_on_every_run(tmp_path, monkeypatch):
    # what a custom env drawing torch.rand() without a generator would see: the same numbers
    from pgpe_rl import train as train_module

    seen = []
    iterate = train_module._Run.iterate

    def iterate_and_draw(self, it):
        seen.append(torch.rand(()).item())
        return iterate(self, it)

    monkeypatch.setattr(train_module._Run, "iterate", iterate_and_draw)
    _run(tmp_path, "a")
    _run(tmp_path, "b", consumed=1000)
    assert seen[:2] == seen[2:]
