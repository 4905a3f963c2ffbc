"""Common base of the thesis' tasks: a batched, fixed-horizon TorchRL ``EnvBase``.

Every task of §3.4 and §4.3 is a fully observed system whose raw state *is* the observation,
so the env keeps no hidden physical state: ``_step`` reads the state from ``"observation"`` and
the action from ``"action"``. Its only state is a ``torch.Generator`` (seeded by
:meth:`~torchrl.envs.EnvBase.set_seed`), from which the initial states and the transition noise
are drawn in a documented order, so that a test can re-derive every draw.

A subclass writes the dynamics once, as two pure-tensor hooks:

* :meth:`BatchedTaskEnv._initial_state` ``(n) -> [n, obs_dim]``;
* :meth:`BatchedTaskEnv._transition`
  ``(state [n, obs_dim], action [n, k]) -> (next_state, reward [n])``.

``_reset``/``_step`` wrap them in TensorDicts for TorchRL (``env.rollout``, ``Collector``,
``check_env_specs``). :meth:`BatchedTaskEnv.fused_rollout` runs the *same* hooks in a plain
tensor loop and returns the same TensorDict as ``env.rollout``: TorchRL's per-step TensorDict
bookkeeping costs about 0.1 ms per batched step here, which is most of the time of a batched step
of these cheap tasks at N ≈ 1000 (measured in ``benchmarks/collect.py``).

Episodes never terminate (``done`` and ``terminated`` are always ``False``); their length T is the
collector's horizon (the thesis' fixed-length episodes).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase

__all__ = ["BatchedTaskEnv", "Actor"]

#: A tensor-level policy: observation ``[N, obs_dim]`` → entries to write, ``"action"`` among them.
Actor = Callable[[torch.Tensor], Mapping[str, torch.Tensor]]


class BatchedTaskEnv(EnvBase):
    """Batched fixed-horizon task; batch = number of parallel episodes.

    Args:
        num_envs: number of parallel episodes N (the env's ``batch_size`` is ``[N]``).
        dtype: floating dtype of observations, actions and rewards (float32 by default).
        device: torch device of the env and its generator.
        seed: seed of the env's generator. ``None`` draws one from torch's global RNG, so that
            ``torch.manual_seed`` alone makes a run reproducible.
    """

    #: Dimension of the raw state (= observation) and of the action.
    observation_dim: int = 1
    action_dim: int = 1
    #: We never set ``frame_skip``; substeps (cart-pole) are done inside ``_transition``.
    _has_frame_skip = False

    def __init__(
        self,
        num_envs: int,
        *,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
        seed: int | None = None,
    ) -> None:
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int; got {num_envs!r}")
        if not dtype.is_floating_point:
            raise ValueError(f"dtype must be a floating dtype; got {dtype}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.num_envs = num_envs
        self.dtype = dtype
        self._generator = torch.Generator(device=self.device)
        if seed is None:
            seed = int(torch.randint(0, 2**62, ()).item())
        self._generator.manual_seed(seed)
        n = num_envs
        self.observation_spec = Composite(
            observation=self._make_observation_spec(n), shape=(n,), device=self.device
        )
        self.action_spec = self._make_action_spec(n)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=dtype, device=self.device)
        self.full_done_spec = Composite(
            done=Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device),
            shape=(n,),
            device=self.device,
        )

    # ----------------------------------------------------------------- subclass hooks
    def _make_observation_spec(self, n: int) -> TensorSpec:
        return Unbounded(shape=(n, self.observation_dim), dtype=self.dtype, device=self.device)

    def _make_action_spec(self, n: int) -> TensorSpec:
        return Unbounded(shape=(n, self.action_dim), dtype=self.dtype, device=self.device)

    def _initial_state(self, n: int) -> torch.Tensor:
        """Draw ``n`` initial states ``[n, obs_dim]`` (from ``self._generator`` if random)."""
        raise NotImplementedError

    def _transition(
        self, state: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One decision step: ``(state [n, obs_dim], action [n, k]) → (next_state, reward [n])``."""
        raise NotImplementedError

    # ----------------------------------------------------------------- EnvBase
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(int(seed))

    def _not_done(self) -> torch.Tensor:
        return torch.zeros((self.num_envs, 1), dtype=torch.bool, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        state = self._initial_state(self.num_envs)
        if tensordict is not None:
            mask = tensordict.get("_reset", None)
            old = tensordict.get("observation", None)
            if mask is not None and old is not None:
                # Partial reset: a full batch is drawn (so the draws do not depend on the mask)
                # and the episodes that are not reset keep their state.
                state = torch.where(mask.reshape(self.num_envs, 1), state, old)
        return TensorDict(
            {"observation": state, "done": self._not_done(), "terminated": self._not_done()},
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        next_state, reward = self._transition(
            tensordict.get("observation"), tensordict.get("action")
        )
        return TensorDict(
            {
                "observation": next_state,
                "reward": reward.unsqueeze(-1),
                "done": self._not_done(),
                "terminated": self._not_done(),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    # ----------------------------------------------------------------- fast path
    def fused_rollout(self, max_steps: int, actor: Actor) -> TensorDict:
        """The TensorDict of ``env.rollout(max_steps, policy, break_when_any_done=False)``, fast.

        Runs the same hooks (:meth:`_initial_state`, :meth:`_transition`) with the same generator
        draws, in the same order, as TorchRL's ``rollout`` of this env with a policy that calls
        ``actor`` on ``"observation"``, and returns a TensorDict ``[N, max_steps]`` with the same
        keys and values (``tests/collectors`` checks it entry by entry). The entries are views of
        time-major tensors (``"observation"`` and ``("next", "observation")`` of one
        ``[T+1, N, obs_dim]`` tensor), not contiguous copies.

        Args:
            max_steps: episode length T ≥ 1.
            actor: observation ``[N, obs_dim]`` → mapping of entries ``[N, ...]`` to write at the
                root of each step, ``"action"`` among them.
        """
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1; got {max_steps}")
        state = self._initial_state(self.num_envs)
        states = [state]
        rewards = []
        outs: dict[str, list[torch.Tensor]] = {}
        for _ in range(max_steps):
            out = actor(state)
            for key, value in out.items():
                outs.setdefault(key, []).append(value)
            state, reward = self._transition(state, out["action"])
            states.append(state)
            rewards.append(reward)
        n, t = self.num_envs, max_steps
        # Stacked time-major (contiguous copies, ~8x faster than stacking along dim 1 at
        # N = 10⁵), then viewed as [N, T]: the entries are transposed views, equal in value to
        # env.rollout's contiguous ones.
        all_states = torch.stack(states, dim=0).transpose(0, 1)
        root = {key: torch.stack(values, dim=0).transpose(0, 1) for key, values in outs.items()}
        reward = torch.stack(rewards, dim=0).transpose(0, 1).unsqueeze(-1)

        def not_done() -> torch.Tensor:
            # Expanded (stride 0): an in-place write raises instead of aliasing other entries.
            return torch.zeros((1, 1, 1), dtype=torch.bool, device=self.device).expand(n, t, 1)

        return TensorDict(
            {
                "observation": all_states[:, :-1],
                "done": not_done(),
                "terminated": not_done(),
                **root,
                "next": TensorDict(
                    {
                        "observation": all_states[:, 1:],
                        "reward": reward,
                        "done": not_done(),
                        "terminated": not_done(),
                    },
                    batch_size=(n, t),
                    device=self.device,
                ),
            },
            batch_size=(n, t),
            device=self.device,
        )
