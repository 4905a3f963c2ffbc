"""The helpers of the humanoid reaching recipes (pgpe_rl.experiments.reaching, fig4_12)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pgpe_rl.experiments.fig4_12 import half_displacement_step
from pgpe_rl.experiments.reaching import (
    MethodRun,
    ReachingConfig,
    compose_train_config,
    learned_policy_film,
    mean_policy_theta,
    reach_step,
    scaled,
    typical_trial,
)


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


def test_learned_policy_film_writes_the_filmstrip_and_the_animation(tmp_path):
    """The quick config's sizes; the typical trial (median return of 3) is the one animated."""
    import io
    from types import SimpleNamespace

    from omegaconf import OmegaConf
    from PIL import Image, ImageSequence

    from pgpe_rl.envs.render import render_frames

    cfg = OmegaConf.structured(ReachingConfig(quick=True))
    size = scaled(cfg)
    tcfg = compose_train_config(["env=reach_2dof", "algo=iw_pgpe_ob", "env.horizon=12"])
    g = torch.Generator().manual_seed(1)
    eta = torch.randn(3, 8, generator=g, dtype=torch.float64)
    result = SimpleNamespace(params={"eta": eta, "tau": torch.ones(3, 8, dtype=torch.float64)},
                             eval_steps=torch.tensor([0, 4]), mean_policy_return=torch.zeros(2, 3))
    film = learned_policy_film(cfg, size, MethodRun("iw_pgpe_ob", "IW-PGPE-OB", result, 0.0, tcfg),
                               str(tmp_path / "fig4_9_filmstrip.png"), "Fig 4.11")
    assert (tmp_path / "fig4_9_filmstrip.png").stat().st_size > 1000
    gif = tmp_path / "fig4_9_reach.gif"
    assert film["animation"] == str(gif)
    with Image.open(io.BytesIO(gif.read_bytes())) as im:
        frames = [(np.asarray(f.convert("RGB")), f.info["duration"]) for f in ImageSequence.Iterator(im)]
    assert frames[0][0].shape == (size["size"][1], size["size"][0], 3)
    assert sum(d for _, d in frames) == 13 * 50  # T + 1 = 13 poses at 20 fps (held ones merged)
    # the last pose shown is the typical trial's
    last = render_frames(film["env"].model, film["qpos"][-1:], width=size["size"][0], height=size["size"][1],
                         camera=cfg.camera)[0]
    assert np.abs(frames[-1][0].astype(int) - last).mean() < 3
