"""The 1-D linear toy system of §3.4.1 and §4.3.1.

    s_{t+1} = s_t + a_t + ε,   ε ~ N(0, 0.5²),   s_1 ~ N(0, 1),
    r(s_t, a_t) = exp(−s_t²/2 − a_t²/2) + 1   ∈ (1, 2].

With the linear policy a = θ s the system is stable for θ ∈ (−2, 0) and diverges
geometrically, like |1 + θ|^t, otherwise.
"""

from __future__ import annotations

import torch

from pgpe_rl.envs.base import BatchedTaskEnv

__all__ = ["ToyEnv"]


class ToyEnv(BatchedTaskEnv):
    """Batched toy system of §3.4.1/§4.3.1; observation = state s, action a, both ``[N, 1]``.

    Generator draws, in order: at reset ``randn(N, 1)`` (s_1); at every step ``randn(N, 1)``
    (ε / 0.5).

    Divergence (``../shared/RELIABILITY.md``): an unstable θ (θ > 0 or θ < −2) makes |s| grow like
    |1+θ|^t, which overflows float32 within T = 50 for |1+θ| ≳ 6 and then gives inf − inf = NaN.
    We clamp the state to [−``state_bound``, ``state_bound``] (100 by default), a departure from
    the thesis' equations that changes no reward: r − 1 = exp(−s²/2 − a²/2) is below half an ulp
    of 1 once |s| > 9 (float64; 6 in float32), so every reward with |s| beyond the bound is
    exactly 1 with or without the clamp, and a stable policy started from s_1 ~ N(0, 1) never comes
    near |s| = 100 in the thesis' horizons. Returns therefore stay finite and equal to the
    unclamped system's (``tests/envs/test_toy.py``). ``state_bound=None`` gives the printed
    equations, whose overflow the collector then reports as a non-finite-value error.

    Args:
        num_envs: number of parallel episodes N.
        noise_std: standard deviation of ε (0.5 in the thesis).
        state_bound: clamp of |s|; ``None`` for none.
        dtype, device, seed: see :class:`~pgpe_rl.envs.base.BatchedTaskEnv`.
    """

    observation_dim = 1
    action_dim = 1

    def __init__(
        self,
        num_envs: int,
        *,
        noise_std: float = 0.5,
        state_bound: float | None = 100.0,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
        seed: int | None = None,
    ) -> None:
        if noise_std < 0:
            raise ValueError(f"noise_std must be >= 0; got {noise_std}")
        if state_bound is not None and not state_bound > 0:
            raise ValueError(f"state_bound must be > 0 or None; got {state_bound}")
        self.noise_std = float(noise_std)
        self.state_bound = None if state_bound is None else float(state_bound)
        super().__init__(num_envs, dtype=dtype, device=device, seed=seed)

    def _initial_state(self, n: int) -> torch.Tensor:
        return torch.randn((n, 1), generator=self._generator, dtype=self.dtype, device=self.device)

    def _transition(
        self, state: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        reward = torch.exp(-0.5 * (state * state + action * action)).squeeze(-1) + 1.0
        noise = torch.randn(
            state.shape, generator=self._generator, dtype=self.dtype, device=self.device
        )
        next_state = state + action + self.noise_std * noise
        if self.state_bound is not None:
            next_state = next_state.clamp(-self.state_bound, self.state_bound)
        return next_state, reward
